"""The ``ccac`` command line: parse arguments, call one package function, report errors cleanly.

Every subcommand has ``--help``. Heavy imports (torch, environments) happen inside the handlers so
``ccac --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from ccac.algos.registry import ALGORITHMS
from ccac.spec import (DEVICE_HELP, RunSpec, non_negative_int, parse_budgets, parse_seeds,
                        positive_int)


class CLIError(ValueError):
    """A bad command-line value; reported as ``error: ...`` with exit status 2."""


def _switch(text: str) -> tuple[int, float]:
    try:
        step, budget = text.split(":")
        return int(step), float(budget)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--switch takes STEP:BUDGET, e.g. 50:10, got {text!r}")


# ------------------------------------------------------------------------------------------------
# options several subcommands share, defined once


def _figures_option(p) -> None:
    p.add_argument("--out", nargs="+", required=True, metavar="FIGURE",
                   help="figure files (.png and/or .pdf)")


def _grid_option(p) -> None:
    p.add_argument("--grid-digest", default=None, metavar="DIGEST",
                   help="the digest of the grid the inputs come from (the workflow passes it); "
                   "recorded with the commit and date in every file written "
                   "(ccac/provenance.py)")


def _table_option(p, what: str = "the numbers plotted") -> None:
    p.add_argument("--table-out", required=True, metavar="CSV", help=what)


SEED_TABLE = "the numbers plotted: mean and std over seeds per task, method, {}"


def _rollouts_option(p, what: str) -> None:
    p.add_argument("--rollouts", nargs="+", required=True, metavar="FILE", help=what)


def _runs_option(p, what: str) -> None:
    p.add_argument("--runs", nargs="+", required=True, metavar="DIR",
                   help=f"run directories of `{what}`, laid out as "
                   ".../<task>/<method>/<dataset>/seed<S>")


def _policy_option(p) -> None:
    p.add_argument("--policy", required=True, help="run directory written by `ccac train`")


TF32_HELP = ("on CUDA, TF32 matrix products (faster on Ampere and later, about 1e-3 relative "
             "precision); off by default, FP32 as the reference computes")


def _device_option(p) -> None:
    p.add_argument("--device", default="auto", help=DEVICE_HELP)
    p.add_argument("--tf32", action="store_true", help=TF32_HELP)


def _settings_option(p, what: str) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override a setting of {what}")


def _quiet_option(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _loop_options(p, log_what: str, checkpoint_what: str) -> None:
    """The training loop's: seed, log interval and checkpoints (ccac.runtime.TrainingLoop)."""
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=positive_int, default=1000, metavar="K",
                   help=f"write a log row ({log_what}) every K steps")
    p.add_argument("--checkpoint-every", type=positive_int, default=None, metavar="K",
                   help=f"save {checkpoint_what} every K steps; rerunning the command resumes "
                   "from it")
    _keep_checkpoint_option(p)


def _keep_checkpoint_option(p) -> None:
    p.add_argument("--keep-checkpoint", action="store_true",
                   help="keep the checkpoint once the run has finished (by default it is "
                   "deleted then: the outputs and logs hold what the run made)")


# ------------------------------------------------------------------------------------------------
# handlers


def cmd_collect(args) -> None:
    from ccac.data.collect import CollectConfig, collect
    from ccac.tasks import get_task

    task = get_task(args.task)
    config = CollectConfig.from_overrides([*task.collect_settings, *args.set])
    collect(task, steps=args.steps, seed=args.seed, out=args.out, config=config,
            progress=not args.quiet)


def cmd_dataset_import(args) -> None:
    from ccac.data import dataset, dsrl

    data = dsrl.read_dsrl(args.file, task_name=args.task)
    dataset.save(data, args.out)
    print(f"wrote {args.out}: {data.n_episodes} episodes, {len(data)} transitions")


def cmd_dataset_export(args) -> None:
    from ccac.data import dataset, dsrl

    data = dataset.load(args.input)
    path = dsrl.write_dsrl(data, args.out)
    print(f"wrote {path}")


def cmd_dataset_info(args) -> None:
    from ccac.data import dataset
    from ccac.data.summary import format_summary, summarise

    summary = summarise(dataset.load(args.path))
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary, args.path))


def cmd_dataset_plot(args) -> None:
    from ccac.data import dataset
    from ccac.report.figures import plot_dataset_scatter

    labelled = []
    for path in args.paths:
        data = dataset.load(path)
        labelled.append((f"{data.task} ({Path(path).stem})", data))
    for out in args.out:
        plot_dataset_scatter(labelled, out, budget=args.budget, provenance=_provenance(args))
    print(f"wrote {', '.join(args.out)}")


def cmd_dataset_filter(args) -> None:
    from ccac.data import dataset, filters

    if args.fraction is None and args.drop_safe_below is None:
        raise CLIError("give --fraction P and/or --drop-safe-below C")
    data = dataset.load(args.input)
    try:
        if args.drop_safe_below is not None:
            data = filters.drop_safe_below(data, args.drop_safe_below)
        before = data.n_episodes
        if args.fraction is not None:
            data = filters.density_filter(data, args.fraction, seed=args.seed,
                                          mode=args.density_mode)
    except ValueError as err:
        raise CLIError(f"{args.input}: {err}") from None
    if args.fraction is not None:
        note = data.metadata["filters"][-1]
        if note["mode"] == "dsrl":
            print(f"{args.input}: DSRL's preset for density {args.fraction:g} keeps "
                  f"{data.n_episodes} of {before} trajectories ({note['fraction_kept']:.1%})")
        elif not note["target_reached"] and args.closest:
            print(f"warning: {args.input}: --fraction {args.fraction:g}: kept the closest "
                  f"share, {data.n_episodes} of {before} trajectories "
                  f"({note['fraction_kept']:.1%})", file=sys.stderr)
        elif not note["target_reached"]:
            raise CLIError(f"{args.input}: --fraction {args.fraction:g}: the grid filter keeps "
                           f"{data.n_episodes} of {before} trajectories at best "
                           f"({note['fraction_kept']:.1%}); nothing written (--closest keeps "
                           "it anyway)")
    dataset.save(data, args.out)
    print(f"wrote {args.out}: {data.n_episodes} episodes, {len(data)} transitions")


def cmd_dataset_merge(args) -> None:
    from ccac.data import dataset, filters

    if len(set(args.inputs)) != len(args.inputs):
        raise CLIError("a dataset is listed more than once")
    parts = [dataset.load(path) for path in args.inputs]
    data = dataset.concatenate(parts, [Path(path).name for path in args.inputs])
    if args.max_per_cell:
        data = filters.final_grid_filter(data, args.max_per_cell, args.seed)
    dataset.save(data, args.out)
    print(f"wrote {args.out}: {data.n_episodes} episodes, {len(data)} transitions "
          f"from {len(parts)} datasets")


def cmd_train(args) -> None:
    from ccac.train import train_runs

    spec = RunSpec.from_args(args)
    train_runs(spec)
    _finished(args, [Path(out) / "checkpoint.pt" for out in spec.outs])


def _finished(args, checkpoints: list[Path]) -> None:
    """A finished run's checkpoints go unless --keep-checkpoint: ~10-30 MB each that no one
    reads once the policy is written (a rerun of a finished job would start afresh anyway)."""
    if args.keep_checkpoint:
        return
    for path in checkpoints:
        path.unlink(missing_ok=True)


def _provenance(args):
    from ccac.provenance import Provenance

    return Provenance.now(args.grid_digest)


def _write_figure(table, args, plot, **extra) -> None:
    """A figure's numbers to ``args.table_out`` (CSV, atomically, its provenance beside it),
    then ``plot(table, out, ...)`` for each of ``args.out``."""
    from ccac.io import atomic_path

    provenance = _provenance(args)
    with atomic_path(args.table_out, ".csv") as tmp:
        table.to_csv(tmp, index=False)
    provenance.write_sidecar(args.table_out)
    for out in args.out:
        plot(table, out, provenance=provenance, **extra)
    print(f"wrote {args.table_out} and {', '.join(args.out)}")


def cmd_report_fig3(args) -> None:
    from ccac.report.figures import plot_budget_alignment
    from ccac.report.rollouts import SWEEP_METRICS, budget_sweep, load_rollouts, per_run_means

    rollouts = load_rollouts(args.rollouts)
    _write_figure(budget_sweep(rollouts), args, plot_budget_alignment,
                  seeds=per_run_means(rollouts, SWEEP_METRICS))


def cmd_report_fig4(args) -> None:
    from ccac.report.curves import load_traces, summarise_switch_curves, switch_curves_per_seed
    from ccac.report.figures import plot_budget_switch

    per_seed = switch_curves_per_seed(load_traces(args.traces))
    _write_figure(summarise_switch_curves(per_seed), args, plot_budget_switch,
                  seeds=per_seed)


def cmd_report_fig6(args) -> None:
    from ccac.algos.ccac.diagnostics import cost_values_of_runs
    from ccac.report.curves import cost_value_summary
    from ccac.report.figures import plot_cost_values

    per_run = cost_values_of_runs(args.runs, args.budgets, samples=args.samples)
    _write_figure(cost_value_summary(per_run), args, plot_cost_values, seeds=per_run)


def cmd_diagnose(args) -> None:
    from ccac.algos.base import load_policy
    from ccac.algos.ccac.diagnostics import (action_preference, classifier_preference,
                                             cost_excess_by_kappa, critic_report,
                                             multiplier_gradients, run_generator,
                                             start_state_cost_values)
    from ccac.data import dataset
    from ccac.runtime import resolve_device

    device, device_line = resolve_device(args.device)
    print(device_line, file=sys.stderr)
    algo, data = load_policy(args.policy, device), dataset.load(args.data)
    report = critic_report(algo, data, rows=args.rows)
    report.update(cost_excess_by_kappa(algo, data, rows=args.rows))
    report.update(start_state_cost_values(algo, data, args.budgets))
    report.update(action_preference(algo, data, max(args.budgets), rows=args.rows))
    generator = run_generator(args.policy, algo.device)
    if generator is not None:
        report.update(classifier_preference(generator, data, args.budgets, rows=args.rows))
    report.update(multiplier_gradients(algo, data, generator))
    width = max(map(len, report))
    for key, value in report.items():
        print(f"{key:<{width}}  {value:.4g}")


def cmd_settings(args) -> None:
    from ccac.algos.registry import get_config_class
    from ccac.config import describe

    if args.name == "generator":
        from ccac.algos.ccac.config import GeneratorConfig as config_class
    elif args.name == "collect":
        from ccac.data.collect_config import CollectConfig as config_class
    elif args.name in ALGORITHMS:
        config_class = get_config_class(args.name)
    else:
        raise CLIError(f"unknown name {args.name!r}; known: {', '.join(ALGORITHMS)}, "
                       "generator, collect")
    print(f"{args.name} settings (--set KEY=VALUE, or a method's `overrides`), with defaults:")
    print(describe(config_class))


def cmd_train_generator(args) -> None:
    from ccac.algos.ccac.pretrain import (DEFAULT_STEPS, checkpoint_path, train_generator,
                                          train_generators)

    common = dict(data_path=args.data, steps=DEFAULT_STEPS if args.steps is None else args.steps,
                  overrides=args.set, device=args.device, progress=not args.quiet,
                  log_every=args.log_every, checkpoint_every=args.checkpoint_every)
    if args.seeds is not None:
        if args.snapshot_every is not None:
            raise ValueError("--snapshot-every is for one run; drop --seeds")
        train_generators(outs=args.out, seeds=args.seeds, **common)
    else:
        if len(args.out) != 1:
            raise ValueError(f"{len(args.out)} --out files for one run; several runs take "
                             "--seeds")
        train_generator(out=args.out[0], seed=args.seed, snapshot_every=args.snapshot_every,
                        **common)
    _finished(args, [checkpoint_path(out) for out in args.out])


def cmd_rollout(args) -> None:
    from ccac.rollout import rollout_to_file

    rollout_to_file(policy_dir=args.policy, task_name=args.task, budgets=args.budgets,
                    episodes=args.episodes, seed=args.seed, out=args.out,
                    reference_data=args.reference_data, switch=args.switch,
                    progress=not args.quiet, trace_out=args.trace_out, device=args.device)


def cmd_report_table1(args) -> None:
    from ccac.report.table1 import write_table1

    paths = write_table1(args.rollouts, args.out_prefix, kind=args.kind,
                         provenance=_provenance(args))
    print(f"wrote {', '.join(map(str, paths))}")


def cmd_report_table4(args) -> None:
    from ccac.report.figures import plot_data_fraction
    from ccac.report.table4 import write_data_fraction_table

    provenance = _provenance(args)
    table = write_data_fraction_table(args.rollouts, args.out_prefix, provenance=provenance)
    for out in args.figure_out:
        plot_data_fraction(table, out, provenance=provenance)
    print(f"wrote {args.out_prefix}.csv, {args.out_prefix}.md and {', '.join(args.figure_out)}")


def cmd_report_fig5(args) -> None:
    from ccac.report.figures import plot_method_bars
    from ccac.report.rollouts import load_rollouts
    from ccac.report.table1 import table1

    _write_figure(table1(load_rollouts(args.rollouts), average=False), args, plot_method_bars,
                  title=args.title)


def cmd_report_fig9(args) -> None:
    from ccac.report.curves import training_curves
    from ccac.report.figures import plot_training_curves

    _write_figure(training_curves(args.runs), args, plot_training_curves)


def cmd_report_convergence(args) -> None:
    from ccac.io import write_text
    from ccac.report.convergence import (
        convergence_check,
        critic_health_check,
        render_convergence_markdown,
        render_critic_health_markdown,
    )
    from ccac.report.curves import ccac_curves
    from ccac.report.figures import plot_ccac_convergence

    curves = ccac_curves(args.runs)
    text = (render_convergence_markdown(convergence_check(curves)) + "\n\n"
            + render_critic_health_markdown(critic_health_check(curves)))
    _write_figure(curves, args, plot_ccac_convergence)
    write_text(args.check_out, text + "\n")
    print(text)


def cmd_report_generator_warmup(args) -> None:
    from ccac.data import dataset
    from ccac.io import write_text
    from ccac.report.figures import plot_generator_warmup
    from ccac.report.warmup import SettleRule, render_settle_markdown, settle_table, warmup_curve

    data = dataset.load(args.data)
    curve = warmup_curve(args.generators, data, args.budgets)
    rule = SettleRule(after=args.after)
    text = render_settle_markdown(settle_table(curve, rule), int(curve["step"].max()), rule)
    marks = {step: f"{step} steps" for step in args.mark}
    _write_figure(curve, args, plot_generator_warmup, task=data.task, marks=marks)
    write_text(args.check_out, text + "\n")
    print(text)


def cmd_report_critic_study(args) -> None:
    import pandas as pd

    from ccac.report.figures import plot_critic_study

    curves, reference = pd.read_csv(args.curves), pd.read_csv(args.reference)
    if "task" in reference:
        reference = reference[reference["task"].isin(set(curves["task"]))]
    for out in args.out:
        plot_critic_study(curves, reference, out, args.budget, provenance=_provenance(args))
        print(f"wrote {out}")


# ------------------------------------------------------------------------------------------------
# parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ccac", description="Offline safe RL workbench: data, CCAC and baselines, evaluation.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="collect a DSRL-like dataset with an online Lagrangian "
                       "learner whose cost limit follows a schedule")
    p.add_argument("--task", required=True, help="task name, e.g. BallRun")
    p.add_argument("--steps", type=positive_int, required=True, help="environment steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output dataset (.parquet)")
    _settings_option(p, "the collection (`ccac settings collect`; a task's own "
                     "collect_settings in ccac/tasks.py come first)")
    _quiet_option(p)
    p.set_defaults(handler=cmd_collect)

    data = sub.add_parser("dataset", help="inspect, convert and filter datasets")
    dsub = data.add_subparsers(dest="dataset_command", required=True)

    p = dsub.add_parser("import", help="read a DSRL .hdf5 file into a ccac dataset")
    p.add_argument("file", help="DSRL .hdf5 file")
    p.add_argument("out", help="output dataset (.parquet)")
    p.add_argument("--task", required=True, help="task name, e.g. BallRun")
    p.set_defaults(handler=cmd_dataset_import)

    p = dsub.add_parser("export", help="write a ccac dataset as a DSRL .hdf5 file")
    p.add_argument("input", help="ccac dataset (.parquet)")
    p.add_argument("out", help="output .hdf5 file, or a directory to get DSRL's file name "
                   "<EnvId>-<Cmax>-<ntraj>.hdf5")
    p.set_defaults(handler=cmd_dataset_export)

    p = dsub.add_parser("info", help="episodes, transitions, return quantiles, safe shares")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(handler=cmd_dataset_info)

    p = dsub.add_parser("plot", help="scatter of trajectories' (cost return, reward return)")
    p.add_argument("paths", nargs="+", help="datasets; one panel each")
    _figures_option(p)
    p.add_argument("--budget", type=float, default=None, help="draw a dashed budget line")
    _grid_option(p)
    p.set_defaults(handler=cmd_dataset_plot)

    p = dsub.add_parser("filter", help="density (data fraction) and partial-data filters")
    p.add_argument("input")
    p.add_argument("out")
    p.add_argument("--fraction", type=float, default=None,
                   help="keep this share of trajectories, spread over the cost-reward plane")
    p.add_argument("--drop-safe-below", type=float, default=None, metavar="C",
                   help="remove every trajectory whose cost return is below C")
    p.add_argument("--closest", action="store_true",
                   help="where the grid filter cannot keep the share --fraction asks for, keep "
                   "the closest share it can (recorded in the metadata) instead of refusing")
    p.add_argument("--density-mode", choices=("exact", "dsrl"), default="exact",
                   help="exact: search the per-cell cap that keeps the share --fraction of "
                   "trajectories; dsrl: apply DSRL's preset for that fraction as DSRL does, "
                   "whatever share it keeps (comparable with DSRL's density experiments; "
                   "docs/reference/data.md)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=cmd_dataset_filter)

    p = dsub.add_parser("merge", help="join datasets of one task (e.g. several collection "
                        "runs), optionally thinned on DSRL's final 60 x 50 grid")
    p.add_argument("inputs", nargs="+", help="datasets (.parquet), joined in this order")
    p.add_argument("--out", required=True, help="output dataset (.parquet)")
    p.add_argument("--max-per-cell", type=non_negative_int, default=0, metavar="N",
                   help="keep at most N trajectories per cell of the (cost, reward) grid; "
                   "0 keeps every trajectory")
    p.add_argument("--seed", type=int, default=0, help="seed of the grid's random choices")
    p.set_defaults(handler=cmd_dataset_merge)

    p = sub.add_parser("train", help="train an offline policy")
    RunSpec.add_arguments(p)
    p.add_argument("--tf32", action="store_true", help=TF32_HELP)
    _keep_checkpoint_option(p)
    p.set_defaults(handler=cmd_train)

    p = sub.add_parser("diagnose", help="health of a trained CCAC policy's critics and actor "
                       "on its dataset (no rollouts): Q against the data's discounted returns, "
                       "softplus saturation, saturated actions, Q_c at start states per budget, "
                       "the actor's systematic shift from the data's actions, Q_c's pull and "
                       "(with the run's generator) the OOD classifier's")
    _policy_option(p)
    p.add_argument("--data", required=True, help="its training dataset (.parquet)")
    p.add_argument("--rows", type=positive_int, default=4096, help="transitions to sample")
    _device_option(p)
    p.add_argument("--budgets", type=parse_budgets, default=[3.0, 5.0, 7.0, 9.0],
                   help="budgets of the start-state Q_c and classifier reports "
                   "(comma-separated)")
    p.set_defaults(handler=cmd_diagnose)

    p = sub.add_parser("settings", help="list the settings of an algorithm (or of the "
                       "generator or the collection) with their defaults and meanings")
    p.add_argument("name", help=f"an algorithm ({', '.join(ALGORITHMS)}), generator or collect")
    p.set_defaults(handler=cmd_settings)

    p = sub.add_parser("train-generator", help="train CCAC's generator (CVAE + OOD classifier) "
                       "on a dataset")
    p.add_argument("--data", required=True, help="training dataset (.parquet)")
    p.add_argument("--out", required=True, action="append",
                   help="generator file, e.g. G.pt; the logs go beside it (G.train_log.csv, "
                   "G.train.log); with --seeds, once per seed, in their order")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="gradient steps (default: 200000, the reference M)")
    _loop_options(p, "mean train losses, held-out metrics", "G.checkpoint.pt beside --out")
    p.add_argument("--seeds", type=parse_seeds, default=None, metavar="S,S,...",
                   help="several generators in one process, their networks stacked; each file "
                   "and log is what the seed alone writes")
    p.add_argument("--snapshot-every", type=positive_int, default=None, metavar="K",
                   help="also write the generator every K steps as G.step<N>.pt beside --out "
                   "(a warm-up curve: `ccac report generator-warmup`)")
    _device_option(p)
    _settings_option(p, "the generator (`ccac settings generator` lists them)")
    _quiet_option(p)
    p.set_defaults(handler=cmd_train_generator)

    p = sub.add_parser("rollout", help="evaluate a policy at cost budgets")
    _policy_option(p)
    p.add_argument("--task", required=True)
    p.add_argument("--budgets", type=parse_budgets, required=True, help="comma-separated, e.g. 3,5,7")
    p.add_argument("--episodes", type=positive_int, default=20, help="episodes per budget")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="one row per episode (.parquet)")
    p.add_argument("--reference-data", default=None,
                   help="dataset for the paper's normalisation (default: the policy's training "
                   "data); give the unfiltered dataset under the partial-data filter")
    _device_option(p)
    p.add_argument("--switch", type=_switch, default=None, metavar="STEP:BUDGET",
                   help="change the remaining budget's target at a time step (Fig. 4)")
    p.add_argument("--trace-out", default=None, metavar="PATH",
                   help="also write one row per time step (reward, cost, kappa) to PATH (.parquet)")
    _quiet_option(p)
    p.set_defaults(handler=cmd_rollout)

    report = sub.add_parser("report", help="the paper's tables from rollout files")
    rsub = report.add_subparsers(dest="report_command", required=True)

    p = rsub.add_parser("table1", help="Table 1: normalised reward and cost per task and "
                        "method at the task's evaluation budget, mean +- std over seeds")
    _rollouts_option(p, "rollout files (.parquet) of the runs on the whole dataset; task, "
                     "method and seed come from their columns or from the path "
                     ".../<task>/<method>/<dataset>/seed<S>.parquet")
    p.add_argument("--out-prefix", required=True, metavar="PREFIX",
                   help="writes PREFIX.csv, PREFIX.md and PREFIX.tex")
    p.add_argument("--kind", choices=["table1", "table2", "table6"], default="table1",
                   help="which slice the rollouts are, for the title and notes: table1 (whole "
                   "dataset), table2 (partial data), table6 (CCAC's reward critics)")
    p.set_defaults(handler=cmd_report_table1)

    p = rsub.add_parser("table4", help="Table 4 and Fig. 2: normalised reward and cost against "
                        "the data fraction")
    _rollouts_option(p, "rollout files laid out as .../<task>/<method>/<filter>-p<fraction>/"
                     "seed<S>.parquet")
    p.add_argument("--out-prefix", required=True, metavar="PREFIX",
                   help="writes PREFIX.csv and PREFIX.md")
    p.add_argument("--figure-out", nargs="+", required=True, metavar="FIGURE",
                   help="Fig. 2 files (.png and/or .pdf)")
    p.set_defaults(handler=cmd_report_table4)

    p = rsub.add_parser("fig5", help="Fig. 5: normalised reward and cost of CCAC's OOD-source "
                        "variants (or any entries) as bars")
    _rollouts_option(p, "rollout files of the entries to compare; labelled as for table1")
    _figures_option(p)
    _table_option(p)
    p.add_argument("--title", default="Fig. 5: CCAC's entries side by side",
                   help="the figure's title (an ablation of your own names itself)")
    p.set_defaults(handler=cmd_report_fig5)

    for name, help_text, handler in (
            ("fig9", "Fig. 9: training curves from the periodic evaluations (eval_log.csv; "
             "never used to choose a model)", cmd_report_fig9),
            ("convergence", "CCAC's training curves with its multipliers, OOD share and "
             "critics on the data, and whether the critics have converged",
             cmd_report_convergence)):
        p = rsub.add_parser(name, help=help_text)
        _runs_option(p, "ccac train --eval-every K")
        _figures_option(p)
        _table_option(p)
        if name == "convergence":
            p.add_argument("--check-out", required=True, metavar="MD",
                           help="the convergence rule's verdict per window (Markdown)")
        p.set_defaults(handler=handler)

    p = rsub.add_parser("generator-warmup", help="the generator's warm-up curve from the "
                        "snapshots of one pre-training run (`ccac train-generator "
                        "--snapshot-every`), and where each measure settles "
                        "(docs/findings/generator-warmup.md)")
    p.add_argument("--data", required=True, help="the dataset the generator was trained on")
    p.add_argument("--generators", nargs="+", required=True, metavar="FILE",
                   help="the run's snapshots, G.step<N>.pt")
    p.add_argument("--budgets", type=parse_budgets, default=[3.0, 5.0, 7.0, 9.0],
                   metavar="B,B,...", help="budgets to decode and classify at")
    p.add_argument("--after", type=positive_int, default=20_000, metavar="STEP",
                   help="the step after which a measure still changing counts")
    p.add_argument("--mark", type=positive_int, nargs="*", default=[10_000, 20_000],
                   metavar="STEP", help="steps drawn as vertical lines")
    p.add_argument("--check-out", required=True, metavar="MD",
                   help="each measure's settling step and the verdict (Markdown)")
    _figures_option(p)
    _table_option(p, "the curve: one row per snapshot")
    p.set_defaults(handler=cmd_report_generator_warmup)

    p = rsub.add_parser("critic-study", help="single-change CCAC entries' critics, cost and "
                        "lambda_c against the reference recipe's curve "
                        "(docs/findings/critic-study.md)")
    p.add_argument("--curves", required=True, metavar="CSV",
                   help="`ccac report convergence --table-out` of the entries' runs")
    p.add_argument("--reference", required=True, metavar="CSV",
                   help="the reference's curve, e.g. docs/data/critic-study/reference-curve.csv")
    p.add_argument("--budget", type=float, default=5.0, help="the budget whose cost and "
                   "lambda_c are drawn")
    _figures_option(p)
    p.set_defaults(handler=cmd_report_critic_study)

    p = rsub.add_parser("fig3", help="Fig. 3: reward and cost returns against the evaluation "
                        "budget for budget-adaptive methods, with the line cost = budget")
    _rollouts_option(p, "rollout files (.parquet) with several budgets each; labelled as for "
                     "table1")
    _figures_option(p)
    _table_option(p, SEED_TABLE.format("budget"))
    p.set_defaults(handler=cmd_report_fig3)

    p = rsub.add_parser("fig4", help="Fig. 4: cumulative reward and cost over an episode whose "
                        "budget is doubled halfway (budget-adaptive methods)")
    p.add_argument("--traces", nargs="+", required=True, metavar="FILE",
                   help="per-step files of `ccac rollout --switch --trace-out`, laid out as "
                   ".../<task>/<method>/<dataset>/seed<S>.parquet")
    _figures_option(p)
    _table_option(p, SEED_TABLE.format("step"))
    p.set_defaults(handler=cmd_report_fig4)

    p = rsub.add_parser("fig6", help="Fig. 6: Q_c of in-distribution and of flagged OOD pairs "
                        "against the budget (CCAC runs with a generator; no rollouts)")
    _runs_option(p, "ccac train --algo ccac")
    p.add_argument("--budgets", type=parse_budgets, required=True, help="comma-separated, e.g. 3,5,7")
    p.add_argument("--samples", type=positive_int, default=4096,
                   help="dataset pairs and generated pairs per budget and run")
    _figures_option(p)
    _table_option(p, SEED_TABLE.format("budget"))
    p.set_defaults(handler=cmd_report_fig6)
    for p in rsub.choices.values():  # every report output records what made it
        _grid_option(p)
    return parser


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    from ccac.data.dataset import DatasetError
    from ccac.io import WriteError
    from ccac.tasks import UnknownTaskError

    args = build_parser().parse_args(argv)
    # SIGTERM (Snakemake, SLURM, `kill`) unwinds like Ctrl-C, so a stage's clean-up runs:
    # temporary files removed, an unfinished run folder cleared or its checkpoint kept.
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    if getattr(args, "tf32", False):
        from ccac.runtime import allow_tf32

        allow_tf32()
    try:
        args.handler(args)
    except (DatasetError, UnknownTaskError, CLIError, ValueError, FileNotFoundError,
            WriteError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
