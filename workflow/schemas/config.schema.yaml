$schema: "https://json-schema.org/draft/2020-12/schema"
title: CCAC workflow configuration
description: >
  The experiment grid (tasks x seeds x data fractions x filters x methods) and the settings of
  every stage. Documented in config/README.md. Unknown keys are rejected so a typo fails early.
type: object
additionalProperties: false
required: [tasks, seeds, fractions, filters, methods, data, generator, train, rollout, report]

$defs:
  task:
    type: string
    # Keep in step with ccac/tasks.py (tests/test_workflow.py checks this).
    enum: [BallRun, CarRun, DroneRun, AntRun, BallCircle, CarCircle, DroneCircle, AntCircle,
           HopperVelocity, HalfCheetahVelocity]
  positive_int:
    type: integer
    minimum: 1
  per_task_positive_int:
    type: object
    propertyNames: {$ref: "#/$defs/task"}
    additionalProperties: {$ref: "#/$defs/positive_int"}
  overrides:
    description: KEY=VALUE settings passed as `--set KEY=VALUE` to the ccac subcommand.
    type: object
    propertyNames: {type: string, pattern: "^[A-Za-z_][A-Za-z0-9_]*$"}
    additionalProperties: {type: [string, number, boolean]}

properties:
  tasks:
    description: Tasks of the grid (names from ccac/tasks.py).
    type: array
    items: {$ref: "#/$defs/task"}
    minItems: 1
    uniqueItems: true

  seeds:
    description: Training seeds; each gives one run per task, method and dataset.
    type: array
    items: {type: integer, minimum: 0}
    minItems: 1
    uniqueItems: true

  fractions:
    description: Data fractions p of the density filter (1.0 = no density filter).
    type: array
    items: {type: number, exclusiveMinimum: 0, maximum: 1}
    minItems: 1
    uniqueItems: true

  filters:
    description: Dataset filters; full = the whole dataset, partial = the partial-data filter.
    type: array
    items: {type: string, enum: [full, partial]}
    minItems: 1
    uniqueItems: true

  methods:
    description: Method name -> how to train it; an ablation is another entry.
    type: object
    minProperties: 1
    propertyNames: {type: string, pattern: "^[A-Za-z0-9_]+$"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [algo, steps]
      properties:
        algo:
          description: The `ccac train --algo` name.
          type: string
          enum: [bc_safe, ccac, ccac_variant, ccac_tuned, cql_saute, bcq_lag, bear_lag, cpq, coptidice,
             bcq_lag_fixed, bear_lag_fixed, cpq_fixed, coptidice_fixed, cdt, fisor, trebi, voce]
        steps: {$ref: "#/$defs/positive_int"}
        budget:
          description: Training budget of fixed-threshold methods (default the task's eval budget).
          type: number
          minimum: 0
        tasks:
          description: >-
            The grid's tasks this method runs on (default all), e.g. to run an ablation on a
            subset of the tasks.
          type: array
          items: {$ref: "#/$defs/task"}
          minItems: 1
          uniqueItems: true
        filters:
          description: >-
            The grid's data filters this method runs on (default all). BC-safe clones the
            trajectories within its budget, and the partial filter leaves none, so it skips it.
          type: array
          items: {enum: [full, partial]}
          uniqueItems: true
        fractions:
          description: >-
            The grid's data fractions this method runs on (default all), e.g. [1.0] to keep a
            costly baseline off the density-filtered datasets.
          type: array
          items: {type: number, exclusiveMinimum: 0, maximum: 1}
          uniqueItems: true
        eval_every:
          description: >-
            Steps between this method's periodic evaluations, in place of train.eval_every
            (null = none for this method), e.g. a cheap baseline's curve beside a long run.
          type: [integer, "null"]
          minimum: 1
        costs:
          description: >-
            Measured costs of this entry where its overrides change its size (one thread, ms),
            in place of workflow/costs.yaml's for its algorithm: the job's time limit and its
            place in the queue follow them.
          type: object
          additionalProperties: false
          properties:
            update_ms: {type: number, exclusiveMinimum: 0}
            act_ms: {type: number, exclusiveMinimum: 0}
        overrides: {$ref: "#/$defs/overrides"}

  data:
    type: object
    additionalProperties: false
    required: [seed, filter_seed, collect]
    properties:
      seed:
        description: Seed of the online data collection.
        type: integer
        minimum: 0
      filter_seed:
        description: Seed of the density filter's random choices.
        type: integer
        minimum: 0
      closest_fraction:
        description: >-
          Where the density filter cannot keep a requested data fraction (small data), keep
          the closest share it can instead of failing the job (`ccac dataset filter --closest`).
        type: boolean
        default: false
      density_mode:
        description: >-
          exact (default): the density filter keeps the requested share of trajectories;
          dsrl: it applies DSRL's preset for the fraction as DSRL does, whatever share that
          keeps, for comparison with DSRL's density experiments (`ccac dataset filter
          --density-mode`). dsrl needs a preset for every task and fraction below 1 of the grid.
        enum: [exact, dsrl]
        default: exact
      partial_threshold:
        description: Per-task cost threshold of the partial-data filter (default ccac/tasks.py).
        type: object
        propertyNames: {$ref: "#/$defs/task"}
        additionalProperties: {type: number, minimum: 0}
        default: {}
      collect:
        type: object
        additionalProperties: false
        properties:
          default_steps:
            description: >-
              Environment steps of `ccac collect` for tasks not listed in steps; unset, such
              a task collects as long as DSRL's learner ran on it (`dsrl_collect_steps` of
              ccac/tasks.py).
            $ref: "#/$defs/positive_int"
          steps:
            description: Per-task environment steps of `ccac collect`.
            $ref: "#/$defs/per_task_positive_int"
            default: {}
          runs:
            description: >-
              Online learner runs per task, each seeded with seed + k and joined into the
              task's dataset (DSRL joined several; one run's drift can line up with its cost
              schedule).
            $ref: "#/$defs/positive_int"
            default: 1
          max_per_cell:
            description: >-
              Cap per cell of DSRL's final 60 x 50 (cost, reward) grid over the joined runs;
              0 keeps every trajectory.
            type: integer
            minimum: 0
            default: 0
          threads:
            description: Threads of a collection job.
            $ref: "#/$defs/positive_int"
            default: 1
          overrides:
            $ref: "#/$defs/overrides"
            default: {}

  generator:
    description: CCAC's generator stage (`ccac train-generator`), run for every CCAC method.
    type: object
    additionalProperties: false
    required: [steps]
    properties:
      steps:
        description: Generator pre-training steps M (reference 200000).
        $ref: "#/$defs/positive_int"
      overrides: {$ref: "#/$defs/overrides"}

  train:
    type: object
    additionalProperties: false
    properties:
      device:
        description: Torch device of `ccac train`.
        type: string
        pattern: "^(auto|cpu|cuda(:[0-9]+)?)$"
        default: auto
      tf32:
        description: >
          TF32 matrix products on CUDA in every torch stage (`--tf32`: faster on Ampere and
          later, about 1e-3 relative precision). Absent or false: FP32, as the reference
          computes.
        type: boolean
      log_every:
        description: >
          Steps between log rows of the training and generator jobs (`--log-every` of
          `ccac train` and `ccac train-generator`; null = their default).
        type: [integer, "null"]
        minimum: 1
        default: null
      runs_per_job:
        description: >
          Seeds of one method trained together in one job (`ccac train --seeds`: their networks
          stacked into one batched update) for algorithms with a stacked form (bc_safe,
          bcq_lag and ccac, not its named variants; the others train one seed per job). The
          grid's seeds, in order, split into groups of this size (CCAC's generators too);
          every run still has its own folder, logs, checkpoint and generator.
        type: integer
        minimum: 1
        default: 1
      checkpoint_every:
        description: >
          Steps between checkpoints (`ccac train --checkpoint-every`; null = none). A rerun of
          a failed or interrupted job resumes from the checkpoint in its run directory.
        type: [integer, "null"]
        minimum: 1
        default: null
      keep_checkpoints:
        description: >
          Keep each training and generator job's checkpoint once the job has finished
          (`--keep-checkpoint`). Absent or false: a finished job deletes it (a CCAC run's is
          ~27 MB, a generator's ~11 MB); a failed or interrupted job always keeps its own.
        type: boolean
      eval_every:
        description: >
          Steps between periodic evaluations into eval_log.csv (`ccac train --eval-every`;
          null = none). Training curves only: the saved policy is always the final one.
        type: [integer, "null"]
        minimum: 1
        default: null
      eval_episodes:
        description: Episodes per budget of each periodic evaluation (null = the CLI's 5).
        type: [integer, "null"]
        minimum: 1
        default: null
      eval_budgets:
        description: >
          Budgets of each periodic evaluation (`ccac train --eval-budgets`; null = the run's
          training budget, the task's evaluation budget unless the method sets one).
        type: [array, "null"]
        items: {type: number, minimum: 0}
        minItems: 1
        uniqueItems: true
        default: null

  rollout:
    type: object
    additionalProperties: false
    required: [budgets, episodes]
    properties:
      budgets:
        description: >-
          Evaluation budgets of the tasks without budgets of their own (Run and Circle); each
          task's eval budget is always added.
        type: array
        items: {type: number, minimum: 0}
        minItems: 1
        uniqueItems: true
      task_budgets:
        description: >-
          Evaluation budgets per task, in place of `budgets` (null or absent = the task table's:
          3, 6, ..., 18 for Velocity tasks, `budgets` for the others).
        type: [object, "null"]
        propertyNames: {$ref: "#/$defs/task"}
        additionalProperties:
          type: array
          items: {type: number, minimum: 0}
          minItems: 1
          uniqueItems: true
        default: null
      episodes:
        description: Episodes per budget and run.
        $ref: "#/$defs/positive_int"
      seed_offset:
        description: Rollout seed = seed_offset + training seed.
        type: integer
        minimum: 0
        default: 1000

  extra_rules:
    description: >
      Snakemake files of the grid's own (a table or figure over chosen entries), included after
      the workflow's rules, so their rules can use its helpers (full_rollouts, GRID_DIGEST);
      paths relative to the repository, or absolute. docs/reference/extending.md.
    type: array
    items: {type: string}
    default: []
  cluster:
    description: >
      What a cluster's partitions allow (optional; absent: no limit). Usually given with the
      profile: `--config 'cluster={max_runtime: 4320}'`, or an add-on grid file.
    type: object
    additionalProperties: false
    properties:
      max_runtime:
        description: >
          The longest time limit a job may ask for, in minutes (a partition's MaxTime). A
          training or generator job estimated longer runs as a chain of attempts of at most
          this, each resuming from the last checkpoint (set train.checkpoint_every well below
          it); its rule's retries are as many as the chain needs, plus 2.
        type: integer
        minimum: 1
  report:
    type: object
    additionalProperties: false
    properties:
      scatter_budget:
        description: Budget drawn as a dashed line in the dataset scatter (Fig. 7).
        type: number
        minimum: 0
        default: 5
