"""BCQ-L's training traces, OSRL's code beside ours: per-run summaries, paired sign tests, a plot.

Reads the traces `compare_osrl.py --trace-dir DIR` keeps and the rows of its `--out` CSVs:

    .venv/bin/python benchmarks/peer/trace_summary.py --trace-dir DIR \
        --results results/peer/bcq-lag-decoupled-osrl.csv results/peer/bcq-lag-decoupled-ours.csv \
        --out results/peer/bcq-lag-trace-summary.csv --plot results/peer/bcq-lag-traces.png

Per run: the PID multiplier's mean over all updates, and the reward and cost values at the
actor's actions, Q_r(s, pi(s)) and Q_c(s, pi(s)), over the last ``--tail`` updates; each is
compared between the codes seed by seed (a two-sided sign test, ties dropped) and ranked
against the run's evaluated cost. OSRL's names are mapped to ours: its multiplier is
``loss/lagrangian``, its Q_c the controller's input ``qc_pi``, its Q_r the cost penalty minus
the actor loss (its actor loss is -mean Q_r + penalty).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_osrl import run_stem  # noqa: E402

TRACE = re.compile(r"(?P<code>osrl|ours)-bcq_lag-seed(?P<seed>\d+)(?P<rest>.*)\.csv")
SUMMARIES = ("lagrangian_mean", "q_cost_tail", "q_reward_tail")


def sign_test(differences) -> tuple[int, int, float]:
    """(positives, non-zero differences, two-sided exact p) of a sign test; ties dropped."""
    d = np.asarray(differences, dtype=float)
    d = d[d != 0]
    n, k = len(d), int((d > 0).sum())
    if n == 0:
        return 0, 0, 1.0
    tail = sum(math.comb(n, i) for i in range(min(k, n - k) + 1)) / 2 ** n
    return k, n, min(1.0, 2 * tail)


def in_our_names(trace: pd.DataFrame, code: str) -> pd.DataFrame:
    """step, lagrangian, q_cost_pi, q_reward_pi from either code's trace."""
    if code == "ours":
        return trace[["step", "lagrangian", "q_cost_pi", "q_reward_pi"]]
    return pd.DataFrame({"step": trace["step"], "lagrangian": trace["loss/lagrangian"],
                         "q_cost_pi": trace["qc_pi"],
                         "q_reward_pi": trace["loss/qc_penalty"] - trace["loss/actor_loss"]})


def summarise(trace: pd.DataFrame, tail: int) -> dict:
    """Window means in, run summaries out (equal windows: the mean of means is the mean)."""
    last = trace[trace["step"] > trace["step"].max() - tail]
    return {"lagrangian_mean": trace["lagrangian"].mean(),
            "q_cost_tail": last["q_cost_pi"].mean(), "q_reward_tail": last["q_reward_pi"].mean()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trace-dir", required=True)
    parser.add_argument("--results", nargs="+", required=True,
                        help="compare_osrl.py --out CSVs with the traced runs' rows")
    parser.add_argument("--tail", type=int, default=500, help="updates at the end to average")
    parser.add_argument("--out", required=True, help="CSV, one row per run")
    parser.add_argument("--plot", help="PNG: multiplier and Q_c(s, pi(s)) per seed, both codes")
    args = parser.parse_args(argv)

    results = pd.concat([pd.read_csv(p, keep_default_na=False) for p in args.results])
    results = results[results["algo"] == "bcq_lag"]
    stems = results.apply(lambda r: run_stem(r["code"], r["algo"], int(r["seed"]),
                                             str(r["settings"])), axis=1)
    rows, traces = [], {}
    for path in sorted(Path(args.trace_dir).glob("*-bcq_lag-seed*.csv")):
        match = TRACE.fullmatch(path.name)
        if match is None:
            continue
        code, seed = match["code"], int(match["seed"])
        evaluated = results[stems == path.stem]
        if len(evaluated) != 1:
            raise SystemExit(f"{path}: {len(evaluated)} rows of this run in "
                             f"{', '.join(args.results)} (want 1)")
        settings = str(evaluated["settings"].iloc[0])
        trace = in_our_names(pd.read_csv(path), code)
        traces[code, seed] = trace
        rows.append({"code": code, "seed": seed, "settings": settings,
                     "cost_return": float(evaluated["cost_return"].iloc[0]),
                     "reward_norm": float(evaluated["reward_norm"].iloc[0]),
                     **summarise(trace, args.tail)})
    if not rows:
        raise SystemExit(f"{args.trace_dir}: no BCQ-L traces (<code>-bcq_lag-seed<S>*.csv)")
    table = pd.DataFrame(rows).sort_values(["seed", "code"])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False)
    print(table.to_string(index=False, float_format="%.4g"))

    paired = table.pivot(index="seed", columns="code").dropna()
    print(f"\npaired by seed ({len(paired)} seeds): ours minus OSRL's")
    for name in ("cost_return", *SUMMARIES):
        k, n, p = sign_test(paired[name]["ours"] - paired[name]["osrl"])
        print(f"  {name}: ours higher on {k} of {n}, two-sided sign test p = {p:.3f}")
    print("\nrank correlation with the evaluated cost, over all runs (descriptive):")
    for name in SUMMARIES:
        rho = table[name].rank().corr(table["cost_return"].rank())
        print(f"  {name}: {rho:+.2f}")

    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        seeds = sorted({seed for _, seed in traces})
        fig, axes = plt.subplots(2, len(seeds), figsize=(2.2 * len(seeds), 4.4), squeeze=False,
                                 sharex=True)
        for j, seed in enumerate(seeds):
            for code, colour in (("osrl", "tab:orange"), ("ours", "tab:blue")):
                if (code, seed) not in traces:
                    continue
                trace = traces[code, seed]
                cost = table[(table["code"] == code) & (table["seed"] == seed)]["cost_return"]
                label = f"{'OSRL' if code == 'osrl' else 'ours'}: cost {cost.iloc[0]:.1f}"
                axes[0, j].plot(trace["step"], trace["lagrangian"], color=colour, lw=0.8,
                                label=label)
                axes[1, j].plot(trace["step"], trace["q_cost_pi"], color=colour, lw=0.8)
            axes[0, j].set_title(f"seed {seed}", fontsize=8)
            axes[0, j].legend(fontsize=6)
            axes[1, j].set_xlabel("update", fontsize=7)
        axes[0, 0].set_ylabel("PID multiplier", fontsize=7)
        axes[1, 0].set_ylabel("Q_c(s, pi(s))", fontsize=7)
        for ax in axes.flat:
            ax.tick_params(labelsize=6)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
