"""One algorithm's updates, OSRL's code and ours, from the same weights on the same batches.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/check_updates.py --data results/data/BallRun/full.parquet

Both models start from the same weights (OSRL's, copied into ours) and take the same batches
(drawn here, uniformly with replacement, as OSRL's `TransitionDataset` draws them). The
behaviour cloning's input noise, the one random draw inside an update, is switched off on both
sides (OSRL's noise is 0.1 times the std it is given: it is given zeros), so the updates are
deterministic functions of weights and batch. After every update the script compares every
parameter: the largest relative difference over all tensors,
||ours - OSRL|| / ||OSRL||, is printed per step and must stay under ``--tolerance``; the exit
status says whether it did. COptiDICE (the baseline whose runs first disagreed), BC-safe
(whose kept transitions are compared first) and BCQ-Lag (whose VAE latents both codes draw
from torch's generator, put back between the two updates; the arrays OSRL's script trains on
are compared with ours first).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))  # fsrl.utils.DummyLogger
sys.path.insert(0, str(HERE.parents[1]))  # the ccac package of this checkout

from ccac.algos.base import get_algorithm  # noqa: E402
from ccac.config import apply_overrides  # noqa: E402
from ccac.data import dataset as ccac_dataset  # noqa: E402
from ccac.data.dsrl import dsrl_arrays  # noqa: E402
from ccac.data.sampling import Batch  # noqa: E402
from ccac.tasks import get_task  # noqa: E402

from compare_osrl import OSRL_SETTINGS, osrl_bcq_lag, osrl_data  # noqa: E402


def copy_linear(linear: torch.nn.Linear, layer, member: int) -> None:
    """OSRL's ``nn.Linear`` into member ``member`` of our ``EnsembleLinear``."""
    layer.weight[member].copy_(linear.weight.T)
    layer.bias[member, 0].copy_(linear.bias)


def linears(module: torch.nn.Module) -> list[torch.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


@torch.no_grad()
def copy_coptidice(osrl, ours) -> None:
    for osrl_net, our_net in ((osrl.nu_network, ours.nu), (osrl.chi_network, ours.chi)):
        for member, q in enumerate(osrl_net.q_nets):
            for linear, layer in zip(linears(q), our_net.net.layers, strict=True):
                copy_linear(linear, layer, member)
    trunk = linears(osrl.actor.net)
    for theirs, mine in zip([*trunk, osrl.actor.mu_layer, osrl.actor.log_std_layer],
                            [*linears(ours.actor.trunk), ours.actor.mean, ours.actor.log_std],
                            strict=True):
        mine.weight.copy_(theirs.weight)
        mine.bias.copy_(theirs.bias)
    ours.lagrangian.raw.copy_(osrl.lmbda[0])
    ours.tau.raw.copy_(osrl.tau[0])


def coptidice_pairs(osrl, ours) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Every parameter of OSRL's model beside ours, in OSRL's layout."""
    pairs = {"lambda_raw": (osrl.lmbda[0], ours.lagrangian.raw),
             "tau_raw": (osrl.tau[0], ours.tau.raw)}
    for name, osrl_net, our_net in (("nu", osrl.nu_network, ours.nu),
                                    ("chi", osrl.chi_network, ours.chi)):
        for member, q in enumerate(osrl_net.q_nets):
            for i, (linear, layer) in enumerate(zip(linears(q), our_net.net.layers)):
                pairs[f"{name}{member}.{i}.weight"] = (linear.weight, layer.weight[member].T)
                pairs[f"{name}{member}.{i}.bias"] = (linear.bias, layer.bias[member, 0])
    trunk = linears(osrl.actor.net)
    for i, (theirs, mine) in enumerate(zip(
            [*trunk, osrl.actor.mu_layer, osrl.actor.log_std_layer],
            [*linears(ours.actor.trunk), ours.actor.mean, ours.actor.log_std])):
        pairs[f"actor.{i}.weight"] = (theirs.weight, mine.weight)
        pairs[f"actor.{i}.bias"] = (theirs.bias, mine.bias)
    return pairs


def relative_difference(pairs) -> tuple[float, str]:
    worst, where = 0.0, ""
    for name, (theirs, mine) in pairs.items():
        scale = max(theirs.detach().norm().item(), 1e-12)
        diff = (mine.detach() - theirs.detach()).norm().item() / scale
        if diff > worst:
            worst, where = diff, name
    return worst, where


def batches(data, dones, first, dtype, size: int, steps: int, seed: int):
    """``steps`` uniform batches of ``size`` rows of ``data``, with replacement, as OSRL's
    ``TransitionDataset`` draws them: our ``Batch`` and its fields by name."""
    rng = np.random.default_rng(seed)
    arrays = {"obs": data.observations, "act": data.actions, "reward": data.rewards,
              "cost": data.costs, "next_obs": data.next_observations, "done": dones,
              "first": first, "kappa": data.kappa, "next_kappa": data.next_kappa}
    tensors = {k: torch.as_tensor(np.asarray(v), dtype=dtype) for k, v in arrays.items()}
    for _ in range(steps):
        index = torch.as_tensor(rng.integers(len(data), size=size))
        fields = {k: v[index] for k, v in tensors.items()}
        yield Batch(next_act=fields["act"], **fields), fields


def check(pairs, steps, tolerance: float, verbose: bool, step_both) -> bool:
    """Step both codes ``steps`` times (``step_both() -> extra text``), comparing every
    parameter pair after each; True when the largest relative difference stays within
    ``tolerance``."""
    worst, where = relative_difference(pairs)
    print(f"step 0: largest relative difference {worst:.2e} ({where or 'none'})")
    for step in range(1, steps + 1):
        extra = step_both()
        worst, where = relative_difference(pairs)
        if verbose or step == 1 or step % 20 == 0 or worst > tolerance:
            print(f"step {step}: largest relative difference {worst:.2e} ({where}){extra}",
                  flush=True)
        if worst > tolerance:
            return False
    return True


def check_coptidice(args, data, task, dtype) -> bool:
    from osrl.algorithms import COptiDICE, COptiDICETrainer

    s = OSRL_SETTINGS["coptidice"]
    obs_dim, act_dim = data.obs_dim, data.act_dim
    dones = data.dones.astype(np.float32)
    first = np.r_[1.0, dones[:-1]].astype(np.float32)  # OSRL's is_init: the row after a done
    first_share = float(first.mean())
    zeros = np.float64 if args.float64 else np.float32
    osrl = COptiDICE(state_dim=obs_dim, action_dim=act_dim, max_action=1.0,
                     f_type=s["f_type"], init_state_propotion=first_share,
                     observations_std=np.zeros((1, obs_dim), zeros),
                     actions_std=np.zeros((1, act_dim), zeros),
                     a_hidden_sizes=s["a_hidden_sizes"], c_hidden_sizes=s["c_hidden_sizes"],
                     gamma=s["gamma"], alpha=s["alpha"], cost_ub_epsilon=s["cost_ub_epsilon"],
                     num_nu=s["num_nu"], num_chi=s["num_chi"], cost_limit=args.budget,
                     episode_len=task.horizon)
    trainer = COptiDICETrainer(osrl, None, actor_lr=s["actor_lr"], critic_lr=s["critic_lr"],
                               scalar_lr=s["scalar_lr"], reward_scale=s["reward_scale"],
                               cost_scale=s["cost_scale"])
    cls = get_algorithm("coptidice")
    config = apply_overrides(cls.Config(), ["bc_noise=0", f"value_members={s['num_nu']}",
                                            *args.set])
    ours = cls(config, obs_dim, act_dim, budget=args.budget)
    ours.prepare_data(data)
    ours._cost_threshold = float(osrl.qc_thres)
    ours.first_share = first_share
    copy_coptidice(osrl, ours)
    stream = batches(data, dones, first, dtype, s["batch_size"], args.steps, args.seed)

    def step_both() -> str:
        batch, b = next(stream)
        trainer.train_one_step((b["obs"], b["next_obs"], b["act"],
                                b["reward"] * s["reward_scale"], b["cost"] * s["cost_scale"],
                                b["done"], b["first"]))
        logged = ours.update(batch)
        lam = torch.nn.functional.softplus(osrl.lmbda.detach()).item()
        return (f"; lambda OSRL {lam:.6f} ours {ours.lagrangian().item():.6f}; cost "
                f"estimate ours {float(logged['cost_estimate']):.5f}")

    return check(coptidice_pairs(osrl, ours), args.steps, args.tolerance, args.verbose,
                 step_both)


def check_bc_safe(args, data, task, dtype) -> bool:
    """The trajectories each code keeps (OSRL's ``process_bc_dataset`` in its "safe" mode at
    gamma 1, the undiscounted cost return within the budget), then the updates on them."""
    from osrl.algorithms import BC, BCTrainer
    from osrl.common.dataset import process_bc_dataset

    s = OSRL_SETTINGS["bc_safe"]
    osrl_data = {k: np.copy(v) for k, v in dsrl_arrays(data).items()}
    process_bc_dataset(osrl_data, args.budget, s["gamma"], s["bc_mode"])
    cls = get_algorithm("bc_safe")
    ours = cls(apply_overrides(cls.Config(), args.set), data.obs_dim, data.act_dim,
               budget=args.budget)
    kept = ours.prepare_data(data)
    same_rows = (len(kept) == len(osrl_data["observations"])
                 and np.array_equal(kept.observations, osrl_data["observations"]))
    print(f"kept: OSRL {len(osrl_data['observations'])} transitions, ours {len(kept)} "
          f"({kept.n_episodes} episodes); the same rows: {same_rows}")
    osrl = BC(state_dim=data.obs_dim, action_dim=data.act_dim, max_action=1.0,
              a_hidden_sizes=s["a_hidden_sizes"], episode_len=task.horizon)
    trainer = BCTrainer(osrl, None, actor_lr=s["actor_lr"], bc_mode=s["bc_mode"],
                        cost_limit=args.budget)
    theirs = linears(osrl.actor.pi)
    mine = linears(ours.actor.net)
    with torch.no_grad():
        for a, b in zip(theirs, mine, strict=True):
            b.weight.copy_(a.weight)
            b.bias.copy_(a.bias)
    pairs = {f"actor.{i}.{name}": (getattr(a, name), getattr(b, name))
             for i, (a, b) in enumerate(zip(theirs, mine)) for name in ("weight", "bias")}
    dones = kept.dones.astype(np.float32)
    stream = batches(kept, dones, dones, dtype, s["batch_size"], args.steps, args.seed)

    def step_both() -> str:
        batch, b = next(stream)
        trainer.train_one_step(b["obs"], b["act"])
        ours.update(batch)
        return ""

    return same_rows and check(pairs, args.steps, args.tolerance, args.verbose, step_both)


def bcq_lag_pairs(osrl, ours) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Every parameter of OSRL's BCQ-L beside ours, in OSRL's layout: the VAE (our encoder's
    last layer is OSRL's ``mean`` and ``log_std`` heads stacked), the perturbation actor and
    its target, both critics and their targets (OSRL's ``q1_nets`` then ``q2_nets`` are our
    members 0, 1 and 2, 3)."""
    pairs = {}
    vae, latent = ours.vae, ours.vae.latent_dim
    encoder, decoder = linears(vae.encoder), linears(vae.decoder)
    for name, theirs, mine in (("vae.e1", osrl.vae.e1, encoder[0]),
                               ("vae.e2", osrl.vae.e2, encoder[1]),
                               ("vae.d1", osrl.vae.d1, decoder[0]),
                               ("vae.d2", osrl.vae.d2, decoder[1]),
                               ("vae.d3", osrl.vae.d3, decoder[2])):
        pairs[f"{name}.weight"], pairs[f"{name}.bias"] = ((theirs.weight, mine.weight),
                                                          (theirs.bias, mine.bias))
    for head, rows in (("mean", slice(0, latent)), ("log_std", slice(latent, 2 * latent))):
        theirs = getattr(osrl.vae, head)
        pairs[f"vae.{head}.weight"] = (theirs.weight, encoder[2].weight[rows])
        pairs[f"vae.{head}.bias"] = (theirs.bias, encoder[2].bias[rows])
    for name, theirs, mine in (("actor", osrl.actor, ours.actor),
                               ("actor_target", osrl.actor_old, ours.actor_target)):
        for i, (a, b) in enumerate(zip(linears(theirs.pi), linears(mine.net), strict=True)):
            pairs[f"{name}.{i}.weight"], pairs[f"{name}.{i}.bias"] = ((a.weight, b.weight),
                                                                      (a.bias, b.bias))
    for name, theirs, mine in (
            ("critic", osrl.critic, ours.reward_critic),
            ("critic_target", osrl.critic_old, ours.reward_critic_target),
            ("cost_critic", osrl.cost_critic, ours.cost_critic),
            ("cost_critic_target", osrl.cost_critic_old, ours.cost_critic_target)):
        for member, q in enumerate([*theirs.q1_nets, *theirs.q2_nets]):
            for i, (linear, layer) in enumerate(zip(linears(q), mine.net.layers, strict=True)):
                pairs[f"{name}{member}.{i}.weight"] = (linear.weight, layer.weight[member].T)
                pairs[f"{name}{member}.{i}.bias"] = (linear.bias, layer.bias[member, 0])
    return pairs


def check_bcq_lag(args, data, task, dtype) -> bool:
    """OSRL's BCQ-L and ours, with the same weights, batches and VAE latents: torch's global
    generator is put back before our update, which draws its latents in the order and shapes
    OSRL's update draws them (``BCQLag.draw_latents``: the VAE loss's noise, the reward
    target's proposals at s', the cost target's, the actor's), so both see the same numbers.
    The PID multiplier of each is printed beside the weights' difference."""
    from osrl.algorithms import BCQLTrainer

    s = OSRL_SETTINGS["bcq_lag"]
    osrl = osrl_bcq_lag(data.obs_dim, data.act_dim, args.budget, task.horizon)
    if args.init_from:  # a trained model: the late, multiplier-active regime from step 1
        osrl.load_state_dict(torch.load(args.init_from))
    trainer = BCQLTrainer(osrl, None, actor_lr=s["actor_lr"], critic_lr=s["critic_lr"],
                          vae_lr=s["vae_lr"], reward_scale=s["reward_scale"],
                          cost_scale=s["cost_scale"])
    cls = get_algorithm("bcq_lag")
    ours = cls(apply_overrides(cls.Config(), args.set), data.obs_dim, data.act_dim,
               budget=args.budget)
    ours.prepare_data(data)
    print(f"Q_c threshold: OSRL {osrl.qc_thres:.6f}, ours {ours.cost_threshold:.6f}")
    same_data = same_training_data(args.data, data, args.budget)
    pairs = bcq_lag_pairs(osrl, ours)
    with torch.no_grad():
        for theirs, mine in pairs.values():
            mine.copy_(theirs)
    multipliers = []
    control = osrl.controller.control
    osrl.controller.control = lambda qc: multipliers.append(control(qc)) or multipliers[-1]
    dones = data.dones.astype(np.float32)
    stream = batches(data, dones, dones, dtype, s["batch_size"], args.steps, args.seed)

    def step_both() -> str:
        batch, b = next(stream)
        rng = torch.get_rng_state()
        trainer.train_one_step(b["obs"], b["next_obs"], b["act"], b["reward"] * s["reward_scale"],
                               b["cost"] * s["cost_scale"], b["done"])
        torch.set_rng_state(rng)
        logged = ours.update(batch)
        return (f"; lambda OSRL {float(multipliers[-1]):.6f} "
                f"ours {float(logged['lagrangian']):.6f}")

    return same_data and check(pairs, args.steps, args.tolerance, args.verbose, step_both)


def same_training_data(path: str, data, budget: float) -> bool:
    """Whether the arrays OSRL's scripts train on (our export read back by DSRL's reader and
    passed through ``pre_process_data``, ``compare_osrl.osrl_data``) are ours, array for array."""
    theirs, _ = osrl_data(path, data.task, budget)
    ours = dsrl_arrays(data)
    equal = {key: np.array_equal(np.asarray(theirs[key], np.float64), np.asarray(v, np.float64))
             for key, v in ours.items()}
    print(f"training data: {len(theirs['observations'])} rows in OSRL's, {len(data)} in ours; "
          + ", ".join(f"{k} {'equal' if v else 'DIFFERENT'}" for k, v in equal.items()))
    return all(equal.values())


CHECKS = {"coptidice": check_coptidice, "bc_safe": check_bc_safe, "bcq_lag": check_bcq_lag}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--algo", default="coptidice", choices=sorted(CHECKS))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-5)
    parser.add_argument("--verbose", action="store_true", help="print every step")
    parser.add_argument("--float64", action="store_true",
                        help="both in double precision, where rounding stops mattering")
    parser.add_argument("--init-from", metavar="PT",
                        help="BCQ-L: start both from these OSRL weights (a .pt of "
                             "compare_osrl.py --trace-dir) instead of a fresh initialisation")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of our entry (osrl_compat=false shows the departures)")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    dtype = torch.float64 if args.float64 else torch.float32
    torch.set_default_dtype(dtype)
    data = ccac_dataset.load(args.data)
    agree = CHECKS[args.algo](args, data, get_task(data.task), dtype)
    print("agree" if agree else f"differ beyond {args.tolerance:g}")
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main())
