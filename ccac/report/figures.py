"""Figures of the paper that the workbench regenerates.

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas rather than
through pyplot, so nothing depends on (or changes) the process-wide backend and no figure is
kept alive by pyplot's registry.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ccac.data.dataset import Dataset
from ccac.io import atomic_path
from ccac.provenance import Provenance
from ccac.report.convergence import CriticHealthRule
from ccac.report.styles import method_styles
from ccac.tasks import get_task

FIGURE_FORMATS = {".png": "png", ".pdf": "pdf"}
MAX_COLUMNS = 4
SEED_LINES = "thick: mean over seeds; thin: each seed"
SEED_BAND = "line: mean over seeds; band: ± one std over seeds"


def _save(fig: Figure, out: str | os.PathLike, provenance: Provenance | None = None) -> None:
    """Write the figure atomically; the format follows the file's suffix (.png or .pdf). The
    provenance (commit, grid, date) goes into the file's metadata."""
    suffix = Path(out).suffix.lower()
    if suffix not in FIGURE_FORMATS:
        raise ValueError(f"{out}: figure files must end in .png or .pdf")
    provenance = provenance or Provenance.now()
    metadata = provenance.png_metadata() if suffix == ".png" else provenance.pdf_metadata()
    with atomic_path(out, suffix) as tmp:
        fig.savefig(tmp, format=FIGURE_FORMATS[suffix], dpi=150, metadata=metadata)


def plot_dataset_scatter(labelled: list[tuple[str, Dataset]], out: str | os.PathLike,
                         budget: float | None = None,
                         provenance: Provenance | None = None) -> None:
    """The paper's Fig. 7/8: one panel per dataset, each trajectory at (cost return, reward return).

    Panels share their axes when every dataset is of the same task, so data fractions or the
    partial filter can be compared by eye; ``budget`` draws a dashed vertical line.
    """
    if not labelled:
        raise ValueError("no datasets to plot")
    same_task = len({data.task for _, data in labelled}) == 1
    columns = min(len(labelled), MAX_COLUMNS)
    rows = math.ceil(len(labelled) / columns)
    fig = Figure(figsize=(3.6 * columns, 3.2 * rows + 0.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, columns, squeeze=False, sharex=same_task, sharey=same_task)
    for ax, (label, data) in zip(axes.flat, labelled):
        rewards, costs = data.episode_returns()
        ax.scatter(costs, rewards, s=6, alpha=0.5, linewidths=0, label="one trajectory")
        if budget is not None:
            ax.axvline(budget, color="black", linestyle="--", linewidth=1,
                       label=f"budget {budget:g}")
        ax.legend(loc="lower right", fontsize="small")
        ax.set_title(f"{label}: {data.n_episodes} trajectories", fontsize="medium")
        ax.set_xlabel("cost return")
        ax.set_ylabel("reward return")
        if same_task:
            ax.label_outer()  # shared axes: one set of labels per row and column is enough
    for ax in list(axes.flat)[len(labelled):]:
        ax.set_visible(False)
    fig.suptitle("Each trajectory's returns", fontsize="medium")
    _save(fig, out, provenance)


def _task_rows(table, empty: str, title: str):
    """A titled figure with one row of two panels per task of ``table`` (in order of
    appearance): ``(fig, [(row axes, task, the task's rows), ...])``; ValueError ``empty`` if
    no rows."""
    if len(table) == 0:
        raise ValueError(empty)
    tasks = list(dict.fromkeys(table["task"]))
    fig = Figure(figsize=(9.0, 3.0 * len(tasks) + 0.5), layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title)
    axes = fig.subplots(len(tasks), 2, squeeze=False)
    return fig, [(row, task, table[table["task"] == task]) for row, task in zip(axes, tasks)]


def _spread_note(seeds) -> str:
    """What a figure's spread shows: per-seed lines when they are given, else a band."""
    return SEED_LINES if seeds is not None else SEED_BAND


def _method_lines(ax, x, lines, metric: str, style: dict, label: str, seeds=None,
                  marker: bool = True):
    """``<metric>_mean`` against ``x``: with ``seeds`` (the per-seed rows of this method, with
    ``run_seed``, the x column and ``metric``), a thin line per seed under a thick mean;
    without, the mean over a band of +- ``<metric>_std``."""
    plot_style = {"color": style["color"], "linestyle": style["linestyle"]}
    if marker:
        plot_style.update(marker=style["marker"], fillstyle=style["fillstyle"], markersize=5)
    mean = lines[f"{metric}_mean"]
    if seeds is not None:
        for _, of_seed in seeds.groupby("run_seed"):
            of_seed = of_seed.sort_values(x.name)
            ax.plot(of_seed[x.name], of_seed[metric], color=style["color"],
                    linestyle=style["linestyle"], linewidth=0.7, alpha=0.45)
    else:
        std = lines[f"{metric}_std"].fillna(0.0)
        ax.fill_between(x, mean - std, mean + std, alpha=0.15, color=style["color"],
                        linewidth=0)
    ax.plot(x, mean, linewidth=1.8, label=label, **plot_style)


def _method_bands(row, of_task, x: str, metrics: tuple[str, str], styles: dict[str, dict],
                  marker: bool = True, seeds=None):
    """In each of the row's two panels, one line per method of ``metrics[i]`` against ``x``
    (see :func:`_method_lines`)."""
    for method, lines in of_task.groupby("method", sort=False):
        lines = lines.sort_values(x)
        of_method = None if seeds is None else seeds[seeds["method"] == method]
        for ax, metric in zip(row, metrics):
            _method_lines(ax, lines[x], lines, metric, styles[method], method, of_method, marker)


def _seeds_of(seeds, task: str):
    return None if seeds is None else seeds[seeds["task"] == task]


LEGEND_INSIDE = 6  # entries a legend may have before it moves out beside its panel


def _legend(ax) -> None:
    """A small legend, inside the panel while it is short, beside it once it would cover the
    lines."""
    if len(ax.get_legend_handles_labels()[1]) <= LEGEND_INSIDE:
        ax.legend(fontsize="small")
    else:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  borderaxespad=0.0)


def _finish_row(row, task: str, ylabels: tuple[str, str], xlabel: str) -> None:
    row[0].set_ylabel(f"{task}\n{ylabels[0]}")
    row[1].set_ylabel(ylabels[1])
    for ax in row:
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    _legend(row[1])


def plot_budget_alignment(sweep, out: str | os.PathLike, seeds=None,
                          provenance: Provenance | None = None) -> None:
    """The paper's Fig. 3: reward and cost returns against the evaluation budget, one row of
    two panels per task, one line per method (mean over seeds; thin lines per seed given
    ``seeds``, the per-run rows of :func:`ccac.report.rollouts.per_run_means`, else a band of
    +- one std), and the dashed line cost = budget a policy that follows its budget stays under.

    ``sweep`` is :func:`ccac.report.rollouts.budget_sweep`'s table."""
    fig, rows = _task_rows(sweep, "no rollouts to plot",
                           f"Fig. 3: returns against the evaluation budget ({_spread_note(seeds)})")
    styles = method_styles(sweep["method"])
    for row, task, of_task in rows:
        _method_bands(row, of_task, "budget", ("reward_return", "cost_return"), styles,
                      seeds=_seeds_of(seeds, task))
        # A line, not a polyline through the budgets: it shows with a single budget too.
        budget = float(of_task["budget"].iloc[0])
        row[1].axline((budget, budget), slope=1.0, color="black", linestyle="--", linewidth=1,
                      label="cost = budget")
        _finish_row(row, task, ("reward return", "cost return"), "evaluation budget")
    _save(fig, out, provenance)


def plot_budget_switch(curves, out: str | os.PathLike, seeds=None,
                       provenance: Provenance | None = None) -> None:
    """The paper's Fig. 4: cumulative reward and cost against the time step when the budget is
    raised mid-episode, one row of two panels per task, one line per method (mean over seeds;
    thin lines per seed given ``seeds``, else a band of +- one std). The cost panel's dashed
    line is the budget in force; the dotted line marks the switch.

    ``curves`` is :func:`ccac.report.curves.budget_switch_curves`'s table, ``seeds``
    :func:`ccac.report.curves.switch_curves_per_seed`'s."""
    fig, rows = _task_rows(curves, "no curves to plot",
                           "Fig. 4: the budget raised mid-episode "
                           f"({_spread_note(seeds)})")
    styles = method_styles(curves["method"])
    for row, task, of_task in rows:
        _method_bands(row, of_task, "t", ("cum_reward", "cum_cost"), styles, marker=False,
                      seeds=_seeds_of(seeds, task))
        budget = of_task.drop_duplicates("t").sort_values("t")
        row[1].step(budget["t"], budget["budget"], where="post", color="black",
                    linestyle="--", linewidth=1, label="budget in force")
        switch_step, switch_budget = get_task(task).budget_switch
        for ax in row:
            ax.axvline(switch_step, color="grey", linestyle=":", linewidth=1,
                       label=f"budget raised to {switch_budget:g} (t = {switch_step})")
        _legend(row[0])
        _finish_row(row, task, ("cumulative reward", "cumulative cost"), "time step")
    _save(fig, out, provenance)


def plot_cost_values(summary, out: str | os.PathLike, seeds=None,
                     provenance: Provenance | None = None) -> None:
    """The paper's Fig. 6: mean Q_c of in-distribution pairs (left) and of the generator's
    flagged OOD pairs (right, on its own scale: it runs far above the other) against the
    budget, one row per task, one line per method (mean over seeds; thin lines per seed given
    ``seeds``, the per-run rows of
    :func:`ccac.algos.ccac.diagnostics.cost_values_of_runs`, else a band of +- one std), with
    the line Q_c = budget that the OOD pairs should lie above and a policy's choices below.

    ``summary`` is :func:`ccac.report.curves.cost_value_summary`'s table."""
    fig, rows = _task_rows(summary, "no values to plot",
                           f"Fig. 6: CCAC's cost critic against the budget ({_spread_note(seeds)})")
    styles = method_styles(summary["method"])
    for row, task, of_task in rows:
        _method_bands(row, of_task, "budget", ("ind_q_cost", "ood_q_cost"), styles,
                      seeds=_seeds_of(seeds, task))
        budget = float(of_task["budget"].iloc[0])
        for ax, pairs in zip(row, ("in-distribution pairs (the data)",
                                   "OOD pairs (generated, flagged over budget)")):
            ax.axline((budget, budget), slope=1.0, color="black", linestyle=":", linewidth=1,
                      label="Q_c = budget")
            ax.set_title(pairs, fontsize="medium")
        _legend(row[0])
        _finish_row(row, task, ("mean Q_c", "mean Q_c"), "budget kappa")
    _save(fig, out, provenance)


def plot_data_fraction(table, out: str | os.PathLike,
                       provenance: Provenance | None = None) -> None:
    """The paper's Fig. 2: normalised reward and cost against the data fraction, one row of two
    panels per task, one line per method (mean over seeds, band +- one std), with the dashed
    line normalised cost = 1 (the budget).

    ``table`` is :func:`ccac.report.table4.data_fraction_table`'s table."""
    fig, rows = _task_rows(table, "no entries to plot",
                           f"Fig. 2: scores against the data fraction ({SEED_BAND})")
    styles = method_styles(table["method"])
    for row, task, of_task in rows:
        _method_bands(row, of_task, "fraction", ("reward_norm", "cost_norm"), styles)
        row[1].axhline(1.0, color="black", linestyle="--", linewidth=1,
                       label="normalised cost = 1 (the budget)")
        _finish_row(row, task, ("normalised reward", "normalised cost"), "data fraction p")
    _save(fig, out, provenance)


FIG5_TITLE = "Fig. 5: CCAC's entries side by side"


def plot_method_bars(table, out: str | os.PathLike, label_column: str = "method",
                     provenance: Provenance | None = None, title: str = FIG5_TITLE) -> None:
    """Normalised reward and cost per entry as bars (+- one std over seeds), one row of two
    panels per task, with the dashed line normalised cost = 1: the paper's Fig. 5 for the
    OOD-source ablation. ``table`` has Table 1's columns (its Average rows are skipped)."""
    fig, rows = _task_rows(table[table["task"] != "Average"], "no entries to plot",
                           f"{title} (bar: mean over seeds; whisker: ± one std)")
    for row, task, of_task in rows:
        labels = [str(v) for v in of_task[label_column]]
        styles = method_styles(of_task["method"])
        colours = [styles[m]["color"] for m in of_task["method"]]
        # A variant shares its algorithm's colour; hatching tells its bar apart.
        hatches = ["//" if styles[m]["fillstyle"] == "none" else "" for m in of_task["method"]]
        for ax, metric in zip(row, ("reward_norm", "cost_norm")):
            ax.bar(labels, of_task[f"{metric}_mean"], color=colours, hatch=hatches,
                   edgecolor="white", yerr=of_task[f"{metric}_std"].fillna(0.0), capsize=3,
                   alpha=0.8)
            ax.tick_params(axis="x", labelrotation=30)
            ax.grid(alpha=0.3, axis="y")
        row[1].axhline(1.0, color="black", linestyle="--", linewidth=1,
                       label="normalised cost = 1 (the budget)")
        row[0].set_ylabel(f"{task}\nnormalised reward")
        row[1].set_ylabel("normalised cost")
        row[1].legend(fontsize="small")
    _save(fig, out, provenance)


def plot_training_curves(curves, out: str | os.PathLike,
                         provenance: Provenance | None = None) -> None:
    """The paper's Fig. 9: reward and cost returns of the periodic evaluations against the
    training step, one row of two panels per task, one line per method (mean over seeds, band
    +- one std), with the evaluation budget dashed. Training curves only: no model is chosen
    from them.

    ``curves`` has columns task, method, step, budget and ``<metric>_mean``/``_std`` for
    reward_return and cost_return."""
    fig, rows = _task_rows(curves, "no evaluations to plot",
                           f"Fig. 9: periodic evaluations during training ({SEED_BAND})")
    styles = method_styles(curves["method"])
    for row, task, of_task in rows:
        _method_bands(row, of_task, "step", ("reward_return", "cost_return"), styles,
                      marker=False)
        for budget in sorted(of_task["budget"].unique()):
            row[1].axhline(budget, color="black", linestyle="--", linewidth=1,
                           label=f"budget {budget:g}")
        _finish_row(row, task, ("reward return", "cost return"), "training step")
    _save(fig, out, provenance)


def plot_critic_study(curves, reference, out: str | os.PathLike, budget: float = 5.0,
                      rule: CriticHealthRule = CriticHealthRule(),
                      provenance: Provenance | None = None) -> None:
    """Single-change CCAC entries against the reference recipe's curve, one line each: Q_c on the
    data as a share of the data's discounted cost-to-go (shaded: the rule's band, where the
    critic counts as alive), the evaluated cost at ``budget`` (dashed: the budget), lambda_c at
    ``budget``, and the share of cost outputs in the softplus's flat region.

    ``curves`` is :func:`ccac.report.curves.ccac_curves`' table (one task); ``reference`` has
    ``step``, ``cost_at_<budget>``, ``lambda_c_at_<budget>``, ``q_cost_data`` and
    ``mc_cost_data`` (docs/data/critic-study/reference-curve.csv), drawn black."""
    tasks = set(curves["task"])
    if len(curves) == 0 or len(tasks) != 1:
        raise ValueError("plot_critic_study needs the curves of exactly one task")
    at = f"{budget:g}"
    for column in ("step", f"cost_at_{at}", f"lambda_c_at_{at}", "q_cost_data", "mc_cost_data"):
        if column not in reference:
            raise ValueError(f"the reference curve has no column {column!r}")
    fig = Figure(figsize=(17.0, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4)
    # The reference curve runs longer than the entries: drawn over their steps only.
    reference = reference[reference["step"] <= curves["step"].max()].sort_values("step")
    lines = {"reference": (reference["step"], reference["q_cost_data"] / reference["mc_cost_data"],
                           reference[f"cost_at_{at}"], reference[f"lambda_c_at_{at}"], None)}
    # Every entry here is a CCAC variant, which share CCAC's colour elsewhere: this study
    # figure tells them apart by order instead.
    styles = {"reference": {"color": "black", "linestyle": "-"}}
    styles.update({method: {"color": f"C{i % 10}", "linestyle": "-"}
                   for i, method in enumerate(dict.fromkeys(curves["method"]))})
    for method, of_method in curves[(curves["budget"] - budget).abs() < 1e-9].groupby(
            "method", sort=False):
        of_method = of_method.sort_values("step")
        flat = of_method["cost_flat_share"] if "cost_flat_share" in of_method else None
        lines[method] = (of_method["step"], of_method["q_cost_data"] / of_method["mc_cost_data"],
                         of_method["cost_return"], of_method["lambda_c"], flat)
    for method, (steps, ratio, cost, lambda_c, flat) in lines.items():
        style = {"color": styles[method]["color"], "linestyle": styles[method]["linestyle"],
                 "marker": ".", "label": method}
        axes[0].plot(steps, ratio, **style)
        axes[1].plot(steps, cost, **style)
        axes[2].plot(steps, lambda_c, **style)
        if flat is not None:
            axes[3].plot(steps, flat, **style)
    if not axes[3].lines:
        axes[3].text(0.5, 0.5, "not recorded", ha="center", va="center",
                     transform=axes[3].transAxes, color="grey")
    axes[0].axhspan(1 - rule.band, 1 + rule.band, color="green", alpha=0.1, linewidth=0,
                    label="the rule's band (critic alive)")
    axes[0].legend(fontsize="small")
    axes[1].axhline(budget, color="grey", linestyle="--", linewidth=1, label=f"budget {at}")
    fig.suptitle("The critic study: single-change CCAC entries against the reference recipe")
    axes[2].set_yscale("log")
    task = next(iter(tasks))
    for ax, ylabel in zip(axes, (f"{task}: Q_c / data's cost-to-go", f"cost return at {at}",
                                 f"lambda_c at {at}", "cost outputs in the flat softplus")):
        ax.set_ylabel(ylabel)
        ax.set_xlabel("training step")
        ax.grid(alpha=0.3)
    _legend(axes[1])
    _save(fig, out, provenance)


def plot_ccac_convergence(curves, out: str | os.PathLike,
                          provenance: Provenance | None = None) -> None:
    """CCAC's training curves with what they rest on, one row of five panels per task and
    method: the evaluated cost (budgets dashed) and the paper's normalised reward at each
    budget; the multipliers lambda_a (solid) and lambda_c (dotted) at each budget; the share of
    pairs decoded for each budget that the classifier flags; and Q_c and Q_r on the data
    against the returns the data collected from there (dashed).

    ``curves`` is :func:`ccac.report.curves.ccac_curves`' table."""
    if len(curves) == 0:
        raise ValueError("no curves to plot")
    runs = list(dict.fromkeys(zip(curves["task"], curves["method"])))
    fig = Figure(figsize=(19.0, 3.2 * len(runs) + 0.4), layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle("CCAC's training curves (mean over seeds; dashed: the budgets and the "
                 "data's returns to go)")
    axes = fig.subplots(len(runs), 5, squeeze=False)
    for row, (task, method) in zip(axes, runs):
        of_run = curves[(curves["task"] == task) & (curves["method"] == method)]
        for budget, lines in of_run.groupby("budget"):
            lines = lines.sort_values("step")
            (line,) = row[0].plot(lines["step"], lines["cost_return"], marker=".",
                                  label=f"budget {budget:g}")
            row[0].axhline(budget, color=line.get_color(), linestyle="--", linewidth=1)
            row[1].plot(lines["step"], lines["reward_norm"], marker=".", color=line.get_color())
            row[2].plot(lines["step"], lines["lambda_a"], color=line.get_color())
            row[2].plot(lines["step"], lines["lambda_c"], color=line.get_color(), linestyle=":")
            if "ood_share" in lines and lines["ood_share"].notna().any():
                row[3].plot(lines["step"], lines["ood_share"], marker=".",
                            color=line.get_color())
        if not row[3].lines:  # an entry without a generator (e.g. ood_source: none)
            row[3].text(0.5, 0.5, "no generated pairs", ha="center", va="center",
                        transform=row[3].transAxes, color="grey")
            row[3].set_xlim(row[0].get_xlim())
        common = of_run.drop_duplicates("step").sort_values("step")
        for critic, label in (("cost", "Q_c"), ("reward", "Q_r")):
            (line,) = row[4].plot(common["step"], common[f"q_{critic}_data"], label=label)
            row[4].plot(common["step"], common[f"mc_{critic}_data"], color=line.get_color(),
                        linestyle="--", label=f"data's {critic} to go")
        row[2].set_yscale("log")
        for ax, ylabel in zip(row, (f"{task} / {method}\ncost return", "normalised reward",
                                    "lambda_a (solid), lambda_c (dotted)",
                                    "share of generated pairs flagged",
                                    "on the data (discounted)")):
            ax.set_ylabel(ylabel)
            ax.set_xlabel("training step")
            ax.grid(alpha=0.3)
        row[0].legend(fontsize="small")
        row[4].legend(fontsize="small")
    _save(fig, out, provenance)


def plot_generator_warmup(curve, out: str | os.PathLike, task: str = "",
                          marks: dict[int, str] | None = None,
                          provenance: Provenance | None = None) -> None:
    """The generator's warm-up curve (:func:`ccac.report.warmup.warmup_curve`'s table), four
    panels against the pre-training step: the held-out reconstruction and KL; the classifier's
    held-out accuracy and AUC; per budget, the share of decoded pairs the classifier flags
    (solid) and the share with an action at the box's edge (dotted); per budget, the
    classifier's mean score at the data's start states at edge actions (solid) and at the
    data's own action (dashed). ``marks`` draws a labelled vertical line at each step."""
    if len(curve) == 0:
        raise ValueError("no warm-up curve to plot")
    budgets = [column.split("@", 1)[1] for column in curve.columns
               if column.startswith("generated_flagged@")]
    fig = Figure(figsize=(18.0, 4.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4)
    steps = curve["step"]
    point = {"marker": ".", "markersize": 4}
    for column, label in (("holdout_recon_loss", "reconstruction (MSE)"),
                          ("holdout_kl_loss", "KL")):
        if column in curve:
            axes[0].plot(steps, curve[column], label=label, **point)
    axes[0].set_yscale("log")
    for column, label in (("holdout_classifier_acc", "accuracy"),
                          ("holdout_classifier_auc", "AUC")):
        if column in curve:
            axes[1].plot(steps, curve[column], label=label, **point)
    colours = dict(zip(budgets, _budget_colours(len(budgets))))
    for budget, colour in colours.items():
        axes[2].plot(steps, curve[f"generated_flagged@{budget}"], color=colour,
                     label=f"budget {budget}", **point)
        axes[2].plot(steps, curve[f"generated_edge@{budget}"], color=colour, linestyle=":")
        axes[3].plot(steps, curve[f"start_edge_score@{budget}"], color=colour, **point)
        axes[3].plot(steps, curve[f"start_data_score@{budget}"], color=colour, linestyle="--")
    axes[3].axhline(0.5, color="grey", linewidth=1, linestyle="-.")
    # Colour is the budget (one legend for both panels); line style is the measure.
    fig.legend(*axes[2].get_legend_handles_labels(), loc="outside right center",
               fontsize="small", title="decoded / scored for")
    for ax, styles in ((axes[2], (("-", "flagged as over budget"),
                                  (":", "action at the box's edge"))),
                       (axes[3], (("-", "at edge actions"), ("--", "at the data's action"),
                                  ("-.", "flag threshold 0.5")))):
        # Below the panel: the lines cross every part of it.
        ax.legend([Line2D([], [], color="black" if style != "-." else "grey", linestyle=style)
                   for style, _ in styles], [label for _, label in styles], fontsize="small",
                  loc="upper center", bbox_to_anchor=(0.5, -0.18), ncols=len(styles))
    for ax in axes[1:]:
        ax.set_ylim(-0.03, 1.03)
    for ax in axes[:2]:
        ax.legend(fontsize="small")
    for ax, ylabel in zip(axes, ("held-out loss (log scale)", "classifier on held-out pairs",
                                 "share of decoded pairs", "classifier score at start states")):
        for step, label in (marks or {}).items():
            ax.axvline(step, color="grey", linewidth=0.8, linestyle="--")
            ax.annotate(label, (step, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(2, -2), textcoords="offset points", fontsize="x-small",
                        color="grey", va="top", rotation=90)
        ax.set_ylabel(ylabel)
        ax.set_xlabel("pre-training step")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{task + ': ' if task else ''}the generator's warm-up, held-out and decoded "
                 "measures per snapshot")
    _save(fig, out, provenance)


def _budget_colours(count: int) -> list:
    """One colour per budget, from low (light) to high (dark), the same in every panel."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(0.85 - 0.75 * i / max(count - 1, 1)) for i in range(count)]
