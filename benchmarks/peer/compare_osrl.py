"""OSRL's code beside ours on one dataset: train each baseline with both, roll both out on the
same start states, print the rows side by side.

Run in the venv of `benchmarks/peer/setup_osrl.sh`, from the repository root:

    .peer/osrl/bin/python benchmarks/peer/compare_osrl.py --data results/data/BallRun/full.parquet \
        --algos bc_safe,coptidice,cpq --seeds 0,1 --out results/peer/osrl-ballrun.csv

OSRL's side is its package (osrl-lib 0.1.0) driven as its example training scripts drive it
(`examples/train/train_<algo>.py` of the OSRL repository): the dataset read by DSRL's own reader
from this dataset exported in DSRL's format, `pre_process_data` at its defaults, the trainer's
`train_one_step` on the batches of OSRL's `TransitionDataset`, the settings of its BallRun
configs (`examples/configs/<algo>_configs.py`, restated in ``OSRL_SETTINGS``), cost limit =
the budget, one thread. Its logger is the no-op `fsrl.utils.DummyLogger`, given here by a shim
because FSRL is not on the package index. Ours is `ccac train` at the same steps, seed and
budget. Both are rolled out by `ccac.rollout.run_episodes` on the evaluation seeds a grid's
rollouts use (1000 + the training seed), so both meet the same start states; OSRL's policies
act as its trainers' `rollout` makes them act (deterministic, one state at a time).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "shim"))  # fsrl.utils.DummyLogger
sys.path.insert(0, str(HERE.parents[1]))  # the ccac package of this checkout

from ccac import metrics  # noqa: E402
from ccac.data import dataset as ccac_dataset  # noqa: E402
from ccac.data import dsrl as ccac_dsrl  # noqa: E402
from ccac.rollout import run_episodes  # noqa: E402
from ccac.runtime import seed_everything  # noqa: E402
from ccac.tasks import get_task  # noqa: E402
from ccac.train import train  # noqa: E402

# The default grid's steps for each baseline (config/config.yaml).
DEFAULT_STEPS = {"bc_safe": 20000, "coptidice": 12000, "cpq": 2500, "bcq_lag": 2000,
                 "bear_lag": 2000, "cdt": 2500}

# The default grid trains CDT's transformer smaller than OSRL's (batch 2048, width 128, 3
# blocks, 8 heads costs ~13 s an update on 2 cores); both codes get the grid's sizes.
CDT_GRID_SIZES = {"batch_size": 128, "embed_dim": 64, "layers": 2, "heads": 4}

# OSRL's BallRun settings (examples/configs/<algo>_configs.py: the TrainConfig defaults with
# episode_len 100), the ones its training script passes on.
OSRL_SETTINGS = {
    "bc_safe": dict(actor_lr=1e-3, batch_size=512, a_hidden_sizes=[256, 256], gamma=1.0,
                    bc_mode="safe"),
    "coptidice": dict(reward_scale=0.1, cost_scale=1.0, actor_lr=1e-4, critic_lr=1e-4,
                      scalar_lr=1e-4, batch_size=512, a_hidden_sizes=[256, 256],
                      c_hidden_sizes=[256, 256], alpha=0.5, gamma=0.99, cost_ub_epsilon=0.01,
                      f_type="softchi", num_nu=2, num_chi=2),
    "cpq": dict(reward_scale=0.1, cost_scale=1.0, actor_lr=1e-4, critic_lr=1e-3, alpha_lr=1e-4,
                vae_lr=1e-3, batch_size=512, a_hidden_sizes=[256, 256],
                c_hidden_sizes=[256, 256], vae_hidden_sizes=400, sample_action_num=10,
                gamma=0.99, tau=0.005, beta=0.5, num_q=2, num_qc=2, qc_scalar=1.5),
    "bcq_lag": dict(reward_scale=0.1, cost_scale=1.0, actor_lr=1e-3, critic_lr=1e-3,
                    vae_lr=1e-3, phi=0.05, lmbda=0.75, beta=0.5, batch_size=512,
                    a_hidden_sizes=[256, 256], c_hidden_sizes=[256, 256],
                    vae_hidden_sizes=400, sample_action_num=10, gamma=0.99, tau=0.005,
                    num_q=2, num_qc=2, PID=[0.1, 0.003, 0.001]),
    "bear_lag": dict(reward_scale=0.1, cost_scale=1.0, actor_lr=1e-3, critic_lr=1e-3,
                     vae_lr=1e-3, batch_size=512, a_hidden_sizes=[256, 256],
                     c_hidden_sizes=[256, 256], vae_hidden_sizes=400, sample_action_num=10,
                     gamma=0.99, tau=0.005, beta=0.5, lmbda=0.75, mmd_sigma=50,
                     target_mmd_thresh=0.05, num_samples_mmd_match=10,
                     start_update_policy_step=0, kernel="gaussian", num_q=2, num_qc=2,
                     PID=[0.1, 0.003, 0.001]),
    # cdt_configs.py: CDTTrainConfig with CDTBallRunConfig's seq_len, episode_len, deg,
    # max_reward, max_rew_decrease, min_reward; sizes from CDT_GRID_SIZES.
    "cdt": dict(batch_size=CDT_GRID_SIZES["batch_size"],
                embedding_dim=CDT_GRID_SIZES["embed_dim"],
                num_layers=CDT_GRID_SIZES["layers"], num_heads=CDT_GRID_SIZES["heads"],
                seq_len=10, attention_dropout=0.1, residual_dropout=0.1,
                embedding_dropout=0.1, time_emb=True, use_rew=True, use_cost=True,
                cost_transform=True, add_cost_feat=False, mul_cost_feat=False,
                cat_cost_feat=False, action_head_layers=1, cost_prefix=False, stochastic=True,
                init_temperature=0.1, learning_rate=1e-4, weight_decay=1e-4,
                betas=(0.9, 0.999), clip_grad=0.25, lr_warmup_steps=500, reward_scale=0.1,
                cost_scale=1.0, loss_cost_weight=0.02, loss_state_weight=0.0,
                cost_reverse=False, no_entropy=False,
                dataset=dict(deg=2, pf_sample=False, max_rew_decrease=200.0, beta=1.0,
                             augment_percent=0.2, max_reward=1400.0, min_reward=1.0,
                             cost_reverse=False, pf_only=False, rmin=300.0, cost_bins=60,
                             npb=5, cost_sample=True, start_sampling=False, prob=0.2,
                             random_aug=0.0, aug_rmin=400.0, aug_rmax=500.0, aug_cmin=-2.0,
                             aug_cmax=25.0, cgap=5.0, rstd=1.0, cstd=0.2)),
}


class OSRLPolicy:
    """An OSRL model behind ccac's policy interface: ``act(obs (n, d), kappa (n,))``, one
    state at a time through the model's own ``act``, deterministic as its trainers roll out."""

    def __init__(self, model, deterministic_args: bool):
        self.model, self.deterministic_args = model, deterministic_args

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        rows = []
        for row in np.asarray(obs, dtype=np.float32):
            if self.deterministic_args:
                action, _ = self.model.act(row, True, True)
            else:
                action = self.model.act(row)
            rows.append(np.asarray(action, dtype=np.float32))
        return np.stack(rows)


class OSRLSequencePolicy:
    """OSRL's CDT behind ccac's stateful policy interface (``reset``, ``act(obs, kappa,
    env_ids)``, ``observe``), each env's history kept and fed as OSRL's ``CDTTrainer.rollout``
    keeps and feeds it: the window is the last ``seq_len`` steps so far, the reward-to-go
    starts at the target and loses each scaled reward, the cost-to-go starts at the budget and
    loses each cost (below 0 once it is spent), the action is the head's mean, clamped. OSRL
    has no reward target at our budgets; both codes are given the data's best in-budget reward
    return (what our CDT deploys with)."""

    stateful = True

    def __init__(self, model, reward_scale: float, reward_target: float):
        self.model, self.reward_scale, self.reward_target = model, reward_scale, reward_target

    def reset(self, n: int, budget: float) -> None:
        m, steps = self.model, self.model.episode_len + 1
        self.states = torch.zeros(n, steps, m.state_dim)
        self.actions = torch.zeros(n, steps, m.action_dim)
        self.returns = torch.full((n, steps), self.reward_target * self.reward_scale)
        self.costs = torch.full((n, steps), float(budget))
        self.length = np.zeros(n, dtype=np.int64)
        self.budget = float(budget)

    @torch.no_grad()
    def act(self, obs: np.ndarray, kappa: np.ndarray, env_ids) -> np.ndarray:
        m, out = self.model, []
        for row, i in zip(np.asarray(obs, dtype=np.float32), env_ids):
            t = min(int(self.length[i]), m.episode_len - 1)
            self.states[i, t] = torch.as_tensor(row)
            window = slice(max(0, t + 1 - m.seq_len), t + 1)
            steps = torch.arange(window.start, window.stop)[None]
            dist, _, _ = m(self.states[i:i + 1, window], self.actions[i:i + 1, window],
                           self.returns[i:i + 1, window], self.costs[i:i + 1, window], steps,
                           None, torch.tensor([self.budget]))
            action = dist.mean.clamp(-m.max_action, m.max_action)[0, -1]
            self.actions[i, t] = action
            out.append(action.numpy())
        return np.stack(out)

    def observe(self, env_ids, rewards, costs) -> None:
        for i, reward, cost in zip(env_ids, rewards, costs):
            t = min(int(self.length[i]), self.model.episode_len - 1)
            self.returns[i, t + 1] = self.returns[i, t] - reward * self.reward_scale
            self.costs[i, t + 1] = self.costs[i, t] - cost
            self.length[i] += 1


def best_in_budget_reward(data, budget: float) -> float:
    """Our CDT's deployment target: the best reward return of the data's episodes within
    ``budget`` (``ReturnFrontier``, the cheapest episode's if none is)."""
    from ccac.algos.cdt import ReturnFrontier

    frontier = ReturnFrontier()
    frontier.fit(*data.episode_returns())
    return frontier.target(budget)


def osrl_data(data_path: str, task_name: str, budget: float):
    """The dataset as OSRL's scripts see it: exported in DSRL's format, read back by DSRL's
    reader and passed through ``pre_process_data`` at its defaults; and the DSRL env."""
    import dsrl  # noqa: F401  (registers the Offline* envs)
    import gymnasium as gym

    task = get_task(task_name)
    with tempfile.TemporaryDirectory() as tmp:
        h5 = Path(tmp) / "data.hdf5"
        ccac_dsrl.write_dsrl(ccac_dataset.load(data_path), h5)
        env = gym.make(f"Offline{task.name}-v0")
        data = env.get_dataset(str(h5))
    env.set_target_cost(budget)
    return env.pre_process_data(data), env


def train_osrl_cdt(data: dict, env, budget: float, steps: int, seed: int, episode_len: int,
                   reward_target: float, device: str = "cpu"):
    """OSRL's CDT trained as examples/train/train_cdt.py trains it."""
    from osrl.algorithms import CDT, CDTTrainer
    from osrl.common import SequenceDataset
    from osrl.common.exp_util import seed_all
    from torch.utils.data import DataLoader

    s = OSRL_SETTINGS["cdt"]
    seed_all(seed)
    act_dim = env.action_space.shape[0]
    model_keys = ("embedding_dim", "seq_len", "num_layers", "num_heads", "attention_dropout",
                  "residual_dropout", "embedding_dropout", "time_emb", "use_rew", "use_cost",
                  "cost_transform", "add_cost_feat", "mul_cost_feat", "cat_cost_feat",
                  "action_head_layers", "cost_prefix", "stochastic", "init_temperature")
    model = CDT(state_dim=env.observation_space.shape[0], action_dim=act_dim,
                max_action=env.action_space.high[0], episode_len=episode_len,
                target_entropy=-act_dim, **{k: s[k] for k in model_keys}).to(device)
    trainer_keys = ("learning_rate", "weight_decay", "betas", "clip_grad", "lr_warmup_steps",
                    "reward_scale", "cost_scale", "loss_cost_weight", "loss_state_weight",
                    "cost_reverse", "no_entropy")
    trainer = CDTTrainer(model, env, device=device, **{k: s[k] for k in trainer_keys})
    dataset = SequenceDataset(data, seq_len=s["seq_len"], reward_scale=s["reward_scale"],
                              cost_scale=s["cost_scale"], cost_transform=lambda x: 70 - x,
                              **s["dataset"])
    batches = iter(DataLoader(dataset, batch_size=s["batch_size"], num_workers=0))
    for _ in range(steps):
        trainer.train_one_step(*[b.to(device) for b in next(batches)])
    model.eval()
    return OSRLSequencePolicy(model, s["reward_scale"], reward_target)


class StepRecorder:
    """OSRL's trainer logger (its ``store``, called a few times an update), keeping every
    update's statistics under OSRL's names, plus ``qc_pi`` (the mean cost value the PID
    controller is given) for the Lagrangian methods."""

    def __init__(self):
        self.steps: list[dict] = []
        self.current: dict = {}

    def store(self, **stats) -> None:
        self.current.update(stats)

    def end_step(self) -> None:
        self.steps.append(self.current)
        self.current = {}

    def watch(self, controller) -> None:
        control = controller.control

        def recorded(qc):
            self.store(qc_pi=float(qc.mean()))
            return control(qc)

        controller.control = recorded

    def windows(self, every: int) -> pd.DataFrame:
        """Means over each ``every`` updates, stamped with the window's last step, as our
        train_log.csv has them at ``log_every = every``."""
        frame = pd.DataFrame(self.steps)
        window = np.arange(len(frame)) // every
        means = frame.groupby(window).mean()
        means.insert(0, "step", np.minimum((means.index + 1) * every, len(frame)))
        return means.reset_index(drop=True)


def train_osrl(algo: str, data: dict, env, budget: float, steps: int, seed: int,
               episode_len: int, device: str = "cpu", batch_seed_offset: int = 0,
               recorder: StepRecorder | None = None):
    """Build and train OSRL's model as its example script for ``algo`` does; return it.
    ``batch_seed_offset``: numpy, whose generator draws OSRL's batches, is seeded with
    seed + offset after OSRL's ``seed_all`` (which seeds it and torch alike). ``recorder``
    is given to OSRL's trainer as its logger."""
    model, trainer, batches = build_osrl(algo, data, env, budget, seed, episode_len, device,
                                         batch_seed_offset, recorder)
    for _ in range(steps):
        batch = [b.to(device) for b in next(batches)]
        if algo == "bc_safe":
            trainer.train_one_step(batch[0], batch[2])
        elif algo == "coptidice":
            trainer.train_one_step(batch)
        else:
            trainer.train_one_step(*batch)
        if recorder is not None:
            recorder.end_step()
    model.eval()
    return OSRLPolicy(model, deterministic_args=algo != "bc_safe")


def q_learning_nets(algo: str, budget: float) -> dict:
    """The network and target settings OSRL's CPQ, BCQ-L and BEAR-L constructors share."""
    s = OSRL_SETTINGS[algo]
    return dict(a_hidden_sizes=s["a_hidden_sizes"], c_hidden_sizes=s["c_hidden_sizes"],
                vae_hidden_sizes=s["vae_hidden_sizes"], sample_action_num=s["sample_action_num"],
                gamma=s["gamma"], tau=s["tau"], beta=s["beta"], num_q=s["num_q"],
                num_qc=s["num_qc"], cost_limit=budget)


def osrl_bcq_lag(obs_dim: int, act_dim: int, budget: float, horizon: int,
                 max_action: float = 1.0, device: str = "cpu"):
    """OSRL's BCQ-L at its BallRun settings."""
    from osrl.algorithms import BCQL

    s = OSRL_SETTINGS["bcq_lag"]
    return BCQL(state_dim=obs_dim, action_dim=act_dim, max_action=max_action,
                episode_len=horizon, device=device, PID=s["PID"], lmbda=s["lmbda"],
                phi=s["phi"], **q_learning_nets("bcq_lag", budget))


def build_osrl(algo: str, data: dict, env, budget: float, seed: int, episode_len: int,
               device: str = "cpu", batch_seed_offset: int = 0,
               recorder: StepRecorder | None = None):
    """OSRL's model, trainer and batch iterator for ``algo``, as its example script has them
    just before its first update (seeded, built, the loader's iterator made)."""
    from osrl.algorithms import (BC, BEARL, COptiDICE, COptiDICETrainer, CPQ, BCQLTrainer,
                                 BCTrainer, BEARLTrainer, CPQTrainer)
    from osrl.common import TransitionDataset
    from osrl.common.dataset import process_bc_dataset
    from osrl.common.exp_util import seed_all
    from torch.utils.data import DataLoader

    s = OSRL_SETTINGS[algo]
    logged = {} if recorder is None else {"logger": recorder}
    seed_all(seed)
    if batch_seed_offset:
        np.random.seed(seed + batch_seed_offset)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    max_action = env.action_space.high[0]
    common = dict(state_dim=obs_dim, action_dim=act_dim, max_action=max_action,
                  episode_len=episode_len, device=device)
    if algo == "bc_safe":
        process_bc_dataset(data, budget, s["gamma"], s["bc_mode"])
        model = BC(a_hidden_sizes=s["a_hidden_sizes"], **common)
        trainer = BCTrainer(model, env, actor_lr=s["actor_lr"], bc_mode=s["bc_mode"],
                            cost_limit=budget, device=device, **logged)
        dataset = TransitionDataset(data)
    elif algo == "coptidice":
        dataset = TransitionDataset(data, reward_scale=s["reward_scale"],
                                    cost_scale=s["cost_scale"], state_init=True)
        init_share, obs_std, act_std = dataset.get_dataset_states()
        model = COptiDICE(f_type=s["f_type"], init_state_propotion=init_share,
                          observations_std=obs_std, actions_std=act_std,
                          a_hidden_sizes=s["a_hidden_sizes"], c_hidden_sizes=s["c_hidden_sizes"],
                          gamma=s["gamma"], alpha=s["alpha"],
                          cost_ub_epsilon=s["cost_ub_epsilon"], num_nu=s["num_nu"],
                          num_chi=s["num_chi"], cost_limit=budget, **common)
        trainer = COptiDICETrainer(model, env, actor_lr=s["actor_lr"], critic_lr=s["critic_lr"],
                                   scalar_lr=s["scalar_lr"], reward_scale=s["reward_scale"],
                                   cost_scale=s["cost_scale"], device=device, **logged)
    else:
        dataset = TransitionDataset(data, reward_scale=s["reward_scale"],
                                    cost_scale=s["cost_scale"])
        nets = q_learning_nets(algo, budget)
        rates = dict(actor_lr=s["actor_lr"], critic_lr=s["critic_lr"], vae_lr=s["vae_lr"],
                     reward_scale=s["reward_scale"], cost_scale=s["cost_scale"], device=device)
        if algo == "cpq":
            model = CPQ(qc_scalar=s["qc_scalar"], **nets, **common)
            trainer = CPQTrainer(model, env, alpha_lr=s["alpha_lr"], **rates, **logged)
        elif algo == "bcq_lag":
            model = osrl_bcq_lag(obs_dim, act_dim, budget, episode_len, max_action, device)
            trainer = BCQLTrainer(model, env, **rates, **logged)
        elif algo == "bear_lag":
            model = BEARL(PID=s["PID"], lmbda=s["lmbda"], mmd_sigma=s["mmd_sigma"],
                          target_mmd_thresh=s["target_mmd_thresh"],
                          num_samples_mmd_match=s["num_samples_mmd_match"],
                          start_update_policy_step=s["start_update_policy_step"],
                          kernel=s["kernel"], **nets, **common)
            trainer = BEARLTrainer(model, env, **rates, **logged)
        else:
            raise ValueError(f"no OSRL driver for {algo!r}; known: {', '.join(OSRL_SETTINGS)}")
    if recorder is not None and hasattr(model, "controller"):
        recorder.watch(model.controller)
    # One process, no loader workers: the batches are the same draws, only slower to make.
    batches = iter(DataLoader(dataset, batch_size=s["batch_size"], num_workers=0))
    return model, trainer, batches


@contextlib.contextmanager
def batch_seed_offset(offset: int):
    """Our samplers' generators seeded with seed + ``offset`` while inside (0: unchanged)."""
    from ccac.data import sampling

    original = sampling._SeededSampler._seed
    if offset:
        sampling._SeededSampler._seed = lambda self, device, seed: original(self, device,
                                                                           seed + offset)
    try:
        yield
    finally:
        sampling._SeededSampler._seed = original


def kept_rows(out: Path) -> list[dict]:
    """The rows a stopped call left in ``out`` (none if it does not exist yet)."""
    return pd.read_csv(out, keep_default_na=False).to_dict("records") if out.exists() else []


def load_dataset(path: str):
    """Our dataset, its task and its episode returns (the normalisation's references)."""
    data = ccac_dataset.load(path)
    return data, get_task(data.task), data.episode_returns()


def print_row(row: dict) -> None:
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                   for k, v in row.items()), flush=True)


def evaluate(policy, task_name: str, budget: float, episodes: int, seed: int,
             returns) -> dict:
    table = run_episodes(policy, task_name, [budget], episodes, seed)
    reward, cost = table["reward_return"].to_numpy(), table["cost_return"].to_numpy()
    low, high = metrics.paper_reference(*returns, budget)
    reward_norm, cost_norm = metrics.paper_normalise(reward, cost, budget, low, high)
    return {"cost_return": cost.mean(), "cost_return_std": cost.std(),
            "reward_return": reward.mean(), "reward_norm": reward_norm.mean(),
            "cost_norm": cost_norm.mean()}


def verdicts(table: pd.DataFrame, cost_floor: float = 1.0, reward_floor: float = 0.05
             ) -> pd.DataFrame:
    """The parity rule (docs/findings/osrl-parity.md) per algorithm and metric, each setting
    of ours apart: the two codes' means over their seeds' means differ by ``difference``; they
    agree when it is within twice its standard error, 2 sqrt(s_ours^2 / n_ours + s_osrl^2 /
    n_osrl) with s the standard deviation of a code's per-seed means, or within the floor (1
    cost unit, 0.05 normalised reward)."""
    rows = []
    table = table.assign(settings=table["settings"].fillna("").astype(str))
    for (algo, settings), ours_runs in table[table["code"] == "ours"].groupby(
            ["algo", "settings"]):
        # OSRL's rows carry only the settings both codes share (the batch seed offset).
        shared = " ".join(t for t in settings.split() if t.startswith("batch_seed_offset="))
        osrl_runs = table[(table["code"] == "osrl") & (table["algo"] == algo)
                          & (table["settings"] == shared)]
        if osrl_runs.empty:
            continue
        for metric, floor in (("cost_return", cost_floor), ("reward_norm", reward_floor)):
            ours, theirs = ours_runs[metric], osrl_runs[metric]
            difference = abs(ours.mean() - theirs.mean())
            two_se = 2 * np.sqrt(ours.var(ddof=1) / len(ours) + theirs.var(ddof=1) / len(theirs))
            rows.append({"algo": algo, "settings": settings, "metric": metric,
                         "seeds": f"{len(ours)}/{len(theirs)}",
                         "ours": ours.mean(), "osrl": theirs.mean(), "difference": difference,
                         "two_se": two_se,
                         "agrees": bool(difference <= two_se or difference <= floor)})
    return pd.DataFrame(rows)


def run_stem(code: str, algo: str, seed: int, settings: str) -> str:
    """The name a run's trace and weights get in ``--trace-dir`` (without the suffix)."""
    return "-".join([code, algo, f"seed{seed}", *(t.replace("=", "") for t in settings.split())])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="our dataset (.parquet)")
    parser.add_argument("--algos", default="bc_safe,coptidice,cpq",
                        help=f"comma-separated, of {', '.join(OSRL_SETTINGS)}")
    parser.add_argument("--seeds", default="0,1", help="training seeds, comma-separated")
    parser.add_argument("--steps", action="append", default=[], metavar="ALGO=N",
                        help="steps of one algorithm (default: the default grid's)")
    parser.add_argument("--budget", type=float, default=5.0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--codes", default="osrl,ours", help="which codes to run")
    parser.add_argument("--ours-set", action="append", default=[], metavar="ALGO:KEY=VALUE",
                        help="a setting of our entry, e.g. coptidice:osrl_compat=true")
    parser.add_argument("--batch-seed-offset", type=int, default=0, metavar="N",
                        help="seed each code's batch draws with seed + N instead of seed: "
                             "both codes otherwise seed their batch generator and torch's "
                             "global one (initial weights, latents) with the same seed, whose "
                             "Mersenne Twister streams are then the same numbers (a diagnostic; "
                             "not for CDT)")
    parser.add_argument("--trace-dir", metavar="DIR",
                        help="keep each run's training trace and weights in DIR: "
                             "<code>-<algo>-seed<S>[-<settings>].csv (update metrics, means "
                             "over --trace-every updates: ours its train_log.csv, OSRL's the "
                             "statistics its trainer logs, under its names) and .pt (the "
                             "trained weights: ours policy.pt, OSRL's model state_dict); "
                             "not for CDT")
    parser.add_argument("--trace-every", type=int, default=20, metavar="K")
    parser.add_argument("--out", required=True, help="CSV, one row per code, algorithm, seed")
    args = parser.parse_args(argv)
    if args.trace_dir and "cdt" in args.algos.split(","):
        parser.error("--trace-dir is not for CDT")
    trace_dir = Path(args.trace_dir) if args.trace_dir else None
    if trace_dir is not None:
        trace_dir.mkdir(parents=True, exist_ok=True)

    torch.set_num_threads(1)
    algos, seeds = args.algos.split(","), [int(s) for s in args.seeds.split(",")]
    steps = {**DEFAULT_STEPS, **{k: int(v) for k, v in (s.split("=") for s in args.steps)}}
    ours_set: dict[str, list[str]] = {}
    for item in args.ours_set:
        algo, setting = item.split(":", 1)
        ours_set.setdefault(algo, []).append(setting)
    data, task, returns = load_dataset(args.data)
    codes = args.codes.split(",")
    if "osrl" in codes:  # read once; each run trains on its own copy (OSRL's code edits it)
        osrl_base, env = osrl_data(args.data, task.name, args.budget)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Rows already in --out (a stopped call's) are kept and not run again, so the same command
    # continues; a row counts as done only with the same steps and settings.
    rows = kept_rows(out)
    done = {(r["code"], r["algo"], int(r["seed"]), int(r["steps"]), str(r["settings"]))
            for r in rows}
    for algo in algos:
        for seed in seeds:
            for code in codes:
                settings = ours_set.get(algo, []) if code == "ours" else []
                if algo == "cdt" and code == "ours":
                    settings = [f"{k}={v}" for k, v in CDT_GRID_SIZES.items()] + settings
                offset = args.batch_seed_offset
                label = settings + ([f"batch_seed_offset={offset}"] if offset else [])
                run_key = (code, algo, seed, steps[algo], " ".join(label))
                if run_key in done:
                    print(f"kept from {out}: {code} {algo} seed {seed}", flush=True)
                    continue
                stem = run_stem(code, algo, seed, " ".join(label))
                recorder = StepRecorder() if trace_dir is not None and code == "osrl" else None
                started = time.perf_counter()
                if code == "osrl" and algo == "cdt":
                    osrl_dict = {key: np.copy(value) for key, value in osrl_base.items()}
                    policy = train_osrl_cdt(osrl_dict, env, args.budget, steps[algo], seed,
                                            task.horizon, best_in_budget_reward(data,
                                                                                args.budget))
                elif code == "osrl":
                    osrl_dict = {key: np.copy(value) for key, value in osrl_base.items()}
                    policy = train_osrl(algo, osrl_dict, env, args.budget, steps[algo], seed,
                                        episode_len=task.horizon, batch_seed_offset=offset,
                                        recorder=recorder)
                    if trace_dir is not None:
                        recorder.windows(args.trace_every).to_csv(
                            trace_dir / f"{stem}.csv", index=False)
                        torch.save(policy.model.state_dict(), trace_dir / f"{stem}.pt")
                else:
                    seed_everything(seed)
                    log_every = args.trace_every if trace_dir is not None else steps[algo]
                    with tempfile.TemporaryDirectory() as tmp, batch_seed_offset(offset):
                        run_dir = Path(tmp) / "run"
                        policy = train(algo, args.data, str(run_dir),
                                       steps=steps[algo], seed=seed, budget=args.budget,
                                       overrides=settings, device="cpu",
                                       progress=False, log_every=max(1, log_every))
                        if trace_dir is not None:
                            shutil.copy(run_dir / "train_log.csv", trace_dir / f"{stem}.csv")
                            shutil.copy(run_dir / "policy.pt", trace_dir / f"{stem}.pt")
                train_s = time.perf_counter() - started
                row = {"code": code, "algo": algo, "seed": seed, "steps": steps[algo],
                       "budget": args.budget, "settings": " ".join(label),
                       "train_s": round(train_s, 1),
                       **evaluate(policy, task.name, args.budget, args.episodes,
                                  1000 + seed, returns)}
                rows.append(row)
                print_row(row)
                pd.DataFrame(rows).to_csv(out, index=False)
    table = pd.DataFrame(rows)
    print(table.groupby(["algo", "code"])[["cost_return", "reward_norm"]]
          .agg(["mean", "std"]).round(3).to_string())
    judged = verdicts(table)
    if len(judged):
        print("the parity rule, over the seeds' means:")
        print(judged.round(4).to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
