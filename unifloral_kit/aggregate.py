"""Across datasets: interquartile mean, median, mean and optimality gap at each tuning budget,
performance profiles, and the probability that one method beats another (Agarwal et al., "Deep RL at
the Edge of the Statistical Precipice", NeurIPS 2021), all through rliable with its stratified
bootstrap.

    python -m unifloral_kit.bandit --results_dir results --aggregate_pulls 1 10 100

The bandit calls this after its tuning-budget curves. The score matrix of a method at a budget of N
pulls has one row per bandit repeat and one column per dataset: the true mean normalised score of
the policy the bandit picked after N pulls (the curve's value at N, before averaging over repeats).
The intervals therefore measure the uncertainty of tuning with N online evaluations among the
trained policies, stratified by dataset. Methods are compared on the datasets all of them share, in
normalised scores only: a dataset without reference scores, or one that some method lacks, is left
out with a one-line note (raw returns are never mixed with scores).
"""

import contextlib
import csv
import itertools
from pathlib import Path

import numpy as np

DEFAULT_PULLS = (1, 10, 100)

GAP_THRESHOLD = (
    100.0  # the optimality gap counts how far scores fall short of the expert's (score 100)
)


@contextlib.contextmanager
def seeded_bootstrap(seed: int):
    """rliable's stratified bootstraps draw their resampling indices from NumPy's global generator
    (the random_state they take does not reach those draws), so the seed goes there, and the
    caller's global state is restored."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def metric_functions() -> dict:
    """name -> function of a (repeats x datasets) score matrix, from rliable."""
    from rliable import metrics

    return {
        "IQM": metrics.aggregate_iqm,
        "median": metrics.aggregate_median,
        "mean": metrics.aggregate_mean,
        "optimality gap": lambda x: metrics.aggregate_optimality_gap(x, gamma=GAP_THRESHOLD),
    }


def shared_datasets(normalised: dict) -> tuple[list[str], list[str]]:
    """The datasets every method has with normalised scores, and a note for each dataset left out.
    `normalised` maps (method, dataset) to whether that method's records there are normalised."""
    methods = sorted({m for m, _ in normalised})
    datasets = sorted({d for _, d in normalised})
    kept, notes = [], []
    for d in datasets:
        raw = [m for m in methods if normalised.get((m, d)) is False]
        missing = [m for m in methods if (m, d) not in normalised]
        if raw:
            notes.append(
                f"{d}: left out of the aggregate (no reference scores for {', '.join(raw)}: raw "
                "returns)"
            )
        elif missing:
            notes.append(f"{d}: left out of the aggregate (no records of {', '.join(missing)})")
        else:
            kept.append(d)
    return kept, notes


def score_matrices(curves: dict, datasets: list[str], pulls: int) -> dict:
    """method -> (repeats x datasets) scores after `pulls` pulls; `curves` maps (method, dataset) to
    the bandit's (repeats x max_pulls) curve of true mean scores."""
    methods = sorted({m for m, _ in curves})
    return {m: np.stack([curves[m, d][:, pulls - 1] for d in datasets], axis=1) for m in methods}


def interval_estimates(matrices: dict, reps: int, confidence: float, seed: int) -> dict:
    """method -> {metric: (estimate, ci_low, ci_high)} with rliable's stratified bootstrap (datasets
    as strata)."""
    from rliable import library as rly

    funcs = metric_functions()
    with seeded_bootstrap(seed):
        point, interval = rly.get_interval_estimates(
            matrices,
            lambda x: np.array([f(x) for f in funcs.values()]),
            reps=reps,
            confidence_interval_size=confidence,
        )
    return {
        m: {
            name: (float(point[m][i]), float(interval[m][0, i]), float(interval[m][1, i]))
            for i, name in enumerate(funcs)
        }
        for m in matrices
    }


def improvement_estimates(matrices: dict, reps: int, confidence: float, seed: int) -> dict:
    """(method, other) -> (P(method > other), ci_low, ci_high): the probability that a run of
    `method` scores more than one of `other` on a dataset drawn at random (Mann-Whitney U), for
    every ordered pair."""
    from rliable import library as rly
    from rliable import metrics

    pairs = {
        f"{a}\t{b}": (matrices[a], matrices[b])
        for a, b in itertools.permutations(sorted(matrices), 2)
    }
    if not pairs:
        return {}
    with seeded_bootstrap(seed):
        point, interval = rly.get_interval_estimates(
            pairs,
            metrics.probability_of_improvement,
            reps=reps,
            confidence_interval_size=confidence,
        )
    return {
        tuple(k.split("\t")): (float(point[k]), *map(float, np.ravel(interval[k]))) for k in pairs
    }


def interval_widths(est: np.ndarray) -> np.ndarray:
    """Error-bar lengths below and above each estimate (rows: estimate, low, high). A percentile
    interval need not contain its point estimate (a median of few distinct scores, say): the bar
    then starts at the estimate."""
    return np.maximum(np.stack([est[:, 0] - est[:, 1], est[:, 2] - est[:, 0]]), 0)


def plot_budgets(ax, rows: int, budgets, estimate_of):
    """One row of markers per budget, each with its interval: estimate_of(budget) -> (rows, 3)."""
    for j, p in enumerate(budgets):
        y = np.arange(rows) + (j - (len(budgets) - 1) / 2) * 0.8 / len(budgets)
        est = np.asarray(estimate_of(p))
        ax.errorbar(
            est[:, 0],
            y,
            xerr=interval_widths(est),
            fmt="o",
            capsize=3,
            color=f"C{j}",
            label=f"{p} pull{'s' * (p > 1)}",
        )


def plot_intervals(estimates: dict, out_dir: Path) -> Path:
    """aggregate.png: one panel per metric, methods as rows, one colour per budget (estimate and
    interval)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets, methods = sorted(estimates), sorted(next(iter(estimates.values())))
    names = list(metric_functions())
    fig, axes = plt.subplots(
        1,
        len(names),
        figsize=(3.6 * len(names), 0.6 + 0.55 * len(methods) * len(budgets)),
        squeeze=False,
    )
    for ax, name in zip(axes[0], names):
        plot_budgets(ax, len(methods), budgets, lambda p: [estimates[p][m][name] for m in methods])
        ax.set_yticks(np.arange(len(methods)), methods if ax is axes[0, 0] else [""] * len(methods))
        ax.set_title(name + (" (lower is better)" if name == "optimality gap" else ""), fontsize=10)
        ax.set_xlabel("normalised score")
        ax.grid(axis="x", alpha=0.3)
    axes[0, -1].legend(fontsize=8, loc="best")
    fig.tight_layout()
    path = out_dir / "aggregate.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_profiles(matrices: dict, pulls: int, reps: int, seed: int, out_dir: Path) -> Path:
    """profiles-<pulls>.png: the fraction of (repeat, dataset) scores above each threshold, with
    rliable's bootstrap band, one curve per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    scores = np.concatenate([m.ravel() for m in matrices.values()])
    taus = np.linspace(min(0.0, scores.min()), max(GAP_THRESHOLD, scores.max()), 81)
    with seeded_bootstrap(seed):
        profiles, cis = rly.create_performance_profile(matrices, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(6, 4))
    colours = {m: f"C{i}" for i, m in enumerate(sorted(matrices))}
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=cis,
        colors=colours,
        ax=ax,
        xlabel=r"normalised score $\tau$",
        labelsize="medium",
        ticklabelsize="small",
    )
    ax.set_ylabel(r"fraction of runs with score $> \tau$")
    ax.set_title(f"performance profiles after {pulls} pull{'s' * (pulls > 1)}")
    ax.legend([plt.Line2D([], [], color=c) for c in colours.values()], list(colours), fontsize=8)
    fig.tight_layout()
    path = out_dir / f"profiles-{pulls}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_improvement(improvement: dict, out_dir: Path) -> Path:
    """improvement.png: P(method > other) with its interval, one row per ordered pair, one colour
    per budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = sorted(improvement)
    pairs = sorted(next(iter(improvement.values())))
    fig, ax = plt.subplots(figsize=(6, 0.8 + 0.5 * len(pairs) * len(budgets)))
    plot_budgets(ax, len(pairs), budgets, lambda p: [improvement[p][pair] for pair in pairs])
    ax.axvline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_yticks(np.arange(len(pairs)), [f"P({a} > {b})" for a, b in pairs])
    ax.set_xlim(0, 1)
    ax.set_xlabel("probability of improvement")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / "improvement.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def aggregate(
    curves: dict,
    normalised: dict,
    pulls: list[int],
    out_dir: Path,
    reps: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    plots: bool = True,
) -> dict:
    """Write aggregate.csv and improvement.csv (and their figures, and one profile figure per
    budget) for the bandit's curves. Returns the estimates ({pulls: {method: {metric: (est, lo,
    hi)}}}), the improvement probabilities, the datasets used, the notes on the datasets left out,
    and the paths written."""
    datasets, notes = shared_datasets(normalised)
    result = {"estimates": {}, "improvement": {}, "datasets": datasets, "notes": notes, "paths": []}
    if not datasets or not pulls:
        result["notes"].append(
            "no dataset is shared by every method with normalised scores: no aggregate written"
            if not datasets
            else "no budget within --max_pulls: no aggregate written"
        )
        return result
    matrices = {p: score_matrices(curves, datasets, p) for p in pulls}
    for p in pulls:
        result["estimates"][p] = interval_estimates(matrices[p], reps, confidence, seed)
        result["improvement"][p] = improvement_estimates(matrices[p], reps, confidence, seed)
    shared = ";".join(datasets)
    agg_path = out_dir / "aggregate.csv"
    with open(agg_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "pulls", "metric", "estimate", "ci_low", "ci_high", "datasets"])
        for p, by_method in result["estimates"].items():
            for m, by_metric in by_method.items():
                writer.writerows([m, p, name, *est, shared] for name, est in by_metric.items())
    imp_path = out_dir / "improvement.csv"
    with open(imp_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["method", "other", "pulls", "probability", "ci_low", "ci_high", "datasets"]
        )
        for p, by_pair in result["improvement"].items():
            writer.writerows([a, b, p, *est, shared] for (a, b), est in by_pair.items())
    result["paths"] += [agg_path, imp_path]
    if plots:
        result["paths"].append(plot_intervals(result["estimates"], out_dir))
        result["paths"] += [
            plot_profiles(matrices[p], p, min(reps, 200), seed, out_dir) for p in pulls
        ]
        if any(result["improvement"].values()):
            result["paths"].append(plot_improvement(result["improvement"], out_dir))
    return result
