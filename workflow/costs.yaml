# What each kind of job costs, as measured: the workflow sizes cluster time limits from it
# (workflow/rules/common.smk: runtime = start_minutes + margin x work, times the attempt), and
# benchmarks/grid_cost.py turns it into a grid's CPU- and GPU-hours (config/README.md).
#
# CPU figures: one thread, BallRun's sizes, each algorithm's default (reference) settings, on a
# 2-core AMD EPYC (torch 2.13.0 CPU build), from
#   python benchmarks/algorithm_speed.py --threads 1 --clock cpu --steps 5 --repeats 2
# run on 2026-12-19 while two one-thread training jobs used both cores (CPU time of the
# benchmark process; an idle core gives somewhat less: CCAC's offline-OOD update took 53 ms
# idle against 87 ms here). CCAC's entries are the reference recipe's, idle, from
# benchmarks/update_speed.py (docs/findings/recipe-speed.md). A 2-core Intel Xeon at 2.0 GHz
# took 1.5-3x these; `margin` covers that.

margin: 3.0          # time limit = this x the measured work (a slower CPU, a busy node)
start_minutes: 10    # plus this, per job: imports, loading data, writing outputs

# ms per training update at one CPU thread.
update_ms:
  bc_safe: 6.1
  bcq_lag: 343.1
  bcq_lag_fixed: 343.1  # as bcq_lag's
  bear_lag: 283.6
  bear_lag_fixed: 283.6  # as bear_lag's
  ccac: 199.0        # the recipe step: policy update plus the generator's fine-tuning step
  ccac_variant: 199.0  # as ccac's (with every departure off it is the same update)
  ccac_tuned: 199.0  # as ccac's, not measured apart: an upper bound (its generator is frozen)
  cdt: 27054.6       # the reference transformer at batch 2048 (the default grid's small one ~0.2 s)
  coptidice: 61.0        # OSRL's update (two nu and two chi networks), from 2026-12-20: 67.8 / 54.1
  coptidice_fixed: 61.0  # as coptidice's (the same computation; the two measured beside other runs)
  cpq: 217.1
  cpq_fixed: 217.1  # as cpq's
  cql_saute: 257.3
  fisor: 484.2
  trebi: 343.6
  voce: 1279.8

# ms of one generator pre-training step at one thread (docs/findings/recipe-speed.md).
generator_update_ms: 116.6

# ms of one `act` call on 10 states (one rollout step of 10 episodes) at one thread; the
# diffusion planners (FISOR, TREBI) sample at every step.
act_ms:
  bc_safe: 0.2
  bcq_lag: 0.3
  bcq_lag_fixed: 0.3  # as bcq_lag's
  bear_lag: 0.1
  bear_lag_fixed: 0.1  # as bear_lag's
  ccac: 0.2
  ccac_variant: 0.2
  ccac_tuned: 0.2
  cdt: 18.1
  coptidice: 0.1
  coptidice_fixed: 0.1  # as coptidice's
  cpq: 0.3
  cpq_fixed: 0.3  # as cpq's
  cql_saute: 0.3
  fisor: 64.2
  trebi: 90531.6
  voce: 0.3

# One update's operators that launch work and its matrix-product GFLOP (algorithm_speed.py's
# ops and GFLOP columns). CCAC's recipe step, counted on the path a GPU takes (no gathering
# of flagged rows, no once-per-budget multiplier: benchmarks/update_speed.py's step with
# gather_ood and dedupe_kappa off, a fresh generator): 563 ops (552 on the CPU's path); about
# 8.43 GFLOP in all (the policy update with offline OOD pairs 4.26, the generator step 3.57,
# and the decoding of the OOD pairs). No GPU has been measured: benchmarks/grid_cost.py estimates a GPU update as
# launch-bound, ops x gpu_launch_us, or FLOP-bound at gpu_tflops, whichever is longer.
update_ops:
  bc_safe: 78
  bcq_lag: 574
  bcq_lag_fixed: 574  # as bcq_lag's
  bear_lag: 653
  bear_lag_fixed: 653  # as bear_lag's
  ccac: 563
  ccac_variant: 563
  ccac_tuned: 563  # as ccac's, an upper bound (its generator is frozen)
  cdt: 901
  coptidice: 519
  coptidice_fixed: 519  # as coptidice's
  cpq: 668
  cpq_fixed: 668  # as cpq's
  cql_saute: 409
  fisor: 1184
  trebi: 2222
  voce: 1696
update_gflop:
  bc_safe: 0.21
  bcq_lag: 14.52
  bcq_lag_fixed: 14.52  # as bcq_lag's
  bear_lag: 14.54
  bear_lag_fixed: 14.54  # as bear_lag's
  ccac: 8.43
  ccac_variant: 8.43
  ccac_tuned: 8.43
  cdt: 305.20
  coptidice: 2.13
  coptidice_fixed: 2.13  # as coptidice's
  cpq: 9.36
  cpq_fixed: 9.36  # as cpq's
  cql_saute: 10.11
  fisor: 22.56
  trebi: 7.51
  voce: 45.85
generator_update_ops: 178
generator_update_gflop: 3.57
gpu_launch_us: 10      # eager PyTorch's cost per operator on a GPU, launch and Python together
gpu_tflops: 20         # a sustained float32 rate of a data-centre GPU on these small matrices

# ms per environment step of `ccac collect` at one thread (simulation and the online learner's
# updates; docs/findings/velocity-tasks.md#collection-cost): benchmarks/collect_speed.py on the 2-core AMD EPYC
# (2026-12-19, CPU time), BallRun from the default grid's collection (1M steps in 582 s),
# CarCircle from a 120000-step collection (3.3 min), HopperVelocity and HalfCheetahVelocity
# from their 1.5M and 2M-step collections on the Intel Xeon (17 and 15 min).
collect_step_ms:
  BallRun: 0.58
  BallCircle: 0.64
  CarRun: 1.04
  CarCircle: 1.65
  DroneRun: 0.44
  DroneCircle: 0.65
  AntRun: 1.36
  AntCircle: 1.46
  HopperVelocity: 0.68
  HalfCheetahVelocity: 0.45
# ms per environment step in a rollout (benchmarks/rollout_speed.py, raw simulator, Intel:
# BallRun 0.55, HopperVelocity 0.38, HalfCheetahVelocity 0.20); the others as their collection.
env_step_ms:
  BallRun: 0.55
  BallCircle: 0.64
  CarRun: 1.04
  CarCircle: 1.65
  DroneRun: 0.44
  DroneCircle: 0.65
  AntRun: 1.36
  AntCircle: 1.46
  HopperVelocity: 0.38
  HalfCheetahVelocity: 0.20
