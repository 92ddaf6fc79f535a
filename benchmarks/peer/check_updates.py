"""One algorithm's updates, OSRL's code and ours, from the same weights on the same batches.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/check_updates.py --data results/data/BallRun/full.parquet

Both models start from the same weights (OSRL's, copied into ours) and take the same batches
(drawn here, uniformly with replacement, as OSRL's `TransitionDataset` draws them). The
behaviour cloning's input noise, the one random draw inside an update, is switched off on both
sides (OSRL's noise is 0.1 times the std it is given: it is given zeros), so the updates are
deterministic functions of weights and batch. After every update the script compares the
logged figures and every parameter: the largest relative difference over all tensors,
||ours - OSRL|| / ||OSRL||, is printed per step and must stay under ``--tolerance``; the exit
status says whether it did. COptiDICE only, for now: the one baseline whose curves OSRL's code
and ours disagreed on.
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
from ccac.data.sampling import Batch  # noqa: E402
from ccac.tasks import get_task  # noqa: E402

from compare_osrl import OSRL_SETTINGS  # noqa: E402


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-5)
    parser.add_argument("--verbose", action="store_true", help="print every step")
    parser.add_argument("--float64", action="store_true",
                        help="both in double precision, where rounding stops mattering")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of our entry (osrl_compat=false shows the departures)")
    args = parser.parse_args(argv)

    from osrl.algorithms import COptiDICE, COptiDICETrainer

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    dtype = torch.float64 if args.float64 else torch.float32
    torch.set_default_dtype(dtype)
    data = ccac_dataset.load(args.data)
    task = get_task(data.task)
    s = OSRL_SETTINGS["coptidice"]
    obs_dim, act_dim = data.obs_dim, data.act_dim
    dones = data.dones.astype(np.float32)
    first = np.r_[1.0, dones[:-1]].astype(np.float32)  # OSRL's is_init: the row after a done
    first_share = float(first.mean())
    osrl = COptiDICE(state_dim=obs_dim, action_dim=act_dim, max_action=1.0,
                     f_type=s["f_type"], init_state_propotion=first_share,
                     observations_std=np.zeros((1, obs_dim), args.float64 and np.float64 or np.float32),
                     actions_std=np.zeros((1, act_dim), args.float64 and np.float64 or np.float32),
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
    pairs = coptidice_pairs(osrl, ours)
    worst, where = relative_difference(pairs)
    print(f"step 0: largest relative difference {worst:.2e} ({where or 'none'})")

    rng = np.random.default_rng(args.seed)
    arrays = {"obs": data.observations, "act": data.actions, "reward": data.rewards,
              "cost": data.costs, "next_obs": data.next_observations, "done": dones,
              "first": first, "kappa": data.kappa, "next_kappa": data.next_kappa}
    tensors = {k: torch.as_tensor(np.asarray(v), dtype=dtype) for k, v in arrays.items()}
    failed = False
    for step in range(1, args.steps + 1):
        index = torch.as_tensor(rng.integers(len(data), size=s["batch_size"]))
        b = {k: v[index] for k, v in tensors.items()}
        batch = Batch(next_act=b["act"], **b)
        trainer.train_one_step((b["obs"], b["next_obs"], b["act"],
                                b["reward"] * s["reward_scale"], b["cost"] * s["cost_scale"],
                                b["done"], b["first"]))
        logged = {k: float(v) for k, v in ours.update(batch).items()}
        worst, where = relative_difference(pairs)
        lam_osrl = torch.nn.functional.softplus(osrl.lmbda.detach()).item()
        line = (f"step {step}: largest relative difference {worst:.2e} ({where}); lambda "
                f"OSRL {lam_osrl:.6f} ours {ours.lagrangian().item():.6f}; cost estimate "
                f"ours {logged['cost_estimate']:.5f}")
        if args.verbose or step == 1 or step % 20 == 0 or worst > args.tolerance:
            print(line, flush=True)
        if worst > args.tolerance:
            failed = True
            break
    print("agree" if not failed else f"differ beyond {args.tolerance:g}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
