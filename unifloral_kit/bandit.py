"""Tuning-budget curves: the score of the policy a UCB bandit picks after N online evaluations.

    python -m unifloral_kit.bandit --results_dir results --out_dir results/bandit

For every (algorithm, dataset, sweep group) found in the records' content, repeat B times:
subsample K trained policies without replacement, run UCB1 over them where one pull is one
episode (a score drawn at random from that policy's saved final-evaluation episodes), and after
each pull record the *true* mean (over all its saved episodes) of the arm with the best
empirical mean among the arms pulled so far. The curve is the mean over repeats, with a
bootstrap confidence interval. This is the released protocol (its evaluation script): UCB1
with alpha 2 on the normalised scores themselves, never rescaled, so alpha means the same for
every method; raw returns where a group has no reference scores (the CSV's `units` column
says which). Unlike the released script, an arm that was never pulled is never reported.
"""

import csv
import json
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from unifloral_kit.aggregate import DEFAULT_PULLS, aggregate
from unifloral_kit.records import iter_records

TABLE_PULLS = (1, 5, 10, 20, 50, 100)


@dataclass
class BanditArgs:
    results_dir: str = "results"  # searched recursively for result records
    out_dir: str | None = None  # CSV and plots; default <results_dir>/bandit
    repeats: int = 1000  # B: bandit runs per (algorithm, dataset)
    policies: int = 8  # K: policies subsampled per run (all of them if fewer exist)
    max_pulls: int = 200  # pulls per bandit run
    # exploration coefficient: bonus sqrt(alpha * ln(t + 1) / n) after t pulls, on the scores
    ucb_alpha: float = 2.0
    confidence: float = 0.95  # bootstrap confidence interval level
    bootstrap: int = 1000  # bootstrap resamples
    seed: int = 0  # seeds subsampling, pulls and bootstrap
    plots: bool = True  # write PNG plots (tuning curves, ranked policies, aggregates)
    aggregate_pulls: tuple[int, ...] = DEFAULT_PULLS  # budgets of the aggregates across datasets


class Group:
    """The policies of one (algorithm, dataset, sweep group): padded episode matrix plus counts."""

    def __init__(self, algorithm, dataset, group, records):
        self.algorithm, self.dataset, self.group = algorithm, dataset, group
        self.label = algorithm if group in (None, algorithm) else f"{algorithm} [{group}]"
        self.diverged = sum(bool(r.meta.get("diverged")) for r in records)
        args = [r.meta["args"] for r in records]
        self.varying = sorted(
            k for k in set().union(*args) if len({json.dumps(a.get(k)) for a in args}) > 1
        )
        self.normalised = all(r.meta["normalised"] for r in records)
        self.units = "normalised score" if self.normalised else "return (unnormalised)"
        episodes = [r.scores if self.normalised else r.returns for r in records]
        self.counts = np.array([len(e) for e in episodes])
        self.episodes = np.zeros((len(episodes), self.counts.max()))
        for i, e in enumerate(episodes):
            self.episodes[i, : len(e)] = e
        self.true_means = np.array([e.mean() for e in episodes])
        self.all_episodes = episodes


def ucb_curves(episodes, counts, true_means, policies, max_pulls, alpha, repeats, rng):
    """Curve (repeats, max_pulls): true mean of the empirically best pulled arm after each pull;
    also the policy pulled and the policy reported at each pull (same shape).

    UCB1 as released: each arm once (in random order), then, after t pulls, the arm maximising
    mean + sqrt(alpha * ln(t + 1) / n) on the unscaled rewards, ties broken at random. An arm never
    pulled is never reported (its empirical mean does not exist; the released script read it as 0).
    """
    num, k = len(counts), min(policies, len(counts))
    arms = np.argsort(rng.random((repeats, num)), axis=1)[:, :k]  # K policies without replacement
    order = np.argsort(rng.random((repeats, k)), axis=1)  # initial round-robin order
    pulls, sums = np.zeros((repeats, k)), np.zeros((repeats, k))
    rows, curve = np.arange(repeats), np.zeros((repeats, max_pulls))
    pulled, reported = np.zeros((repeats, max_pulls), int), np.zeros((repeats, max_pulls), int)
    for t in range(max_pulls):
        if t < k:
            arm = order[:, t]
        else:
            ucb = sums / pulls + np.sqrt(alpha * np.log(t + 1) / pulls)
            arm = np.argmax((ucb == ucb.max(1, keepdims=True)) * rng.random((repeats, k)), axis=1)
        policy = arms[rows, arm]
        episode = (rng.random(repeats) * counts[policy]).astype(int)
        reward = episodes[policy, episode]
        pulls[rows, arm] += 1
        sums[rows, arm] += reward
        empirical = np.where(pulls > 0, sums / np.maximum(pulls, 1), -np.inf)
        best = np.argmax(empirical, axis=1)
        pulled[:, t], reported[:, t] = policy, arms[rows, best]
        curve[:, t] = true_means[reported[:, t]]
    return curve, pulled, reported


def bootstrap_ci(curves, confidence, resamples, rng):
    """Percentile bootstrap of the mean over repeats, for every pull count at once."""
    repeats = len(curves)
    # (resamples, repeats)
    weights = rng.multinomial(repeats, np.full(repeats, 1 / repeats), size=resamples)
    means = weights @ curves / repeats
    tail = 100 * (1 - confidence) / 2
    return np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


def episode_matrix(returns) -> tuple[np.ndarray, np.ndarray]:
    """(policies, max episodes) matrix, zero-padded, and each policy's episode count, from a 2-D
    array or from one 1-D array per policy (ragged: policies with different episode counts)."""
    if isinstance(returns, np.ndarray) and returns.dtype != object:
        if returns.ndim != 2:
            raise ValueError(
                "returns must be 2-D, (policies, episodes), or one 1-D array per policy; got shape "
                f"{returns.shape}"
            )
        rows = list(returns)
    else:
        rows = [np.asarray(r, float) for r in returns]
    if not rows or any(r.ndim != 1 or len(r) == 0 for r in rows):
        raise ValueError("returns need at least one policy, each with a 1-D array of episodes")
    if not all(np.isfinite(r).all() for r in rows):
        raise ValueError("returns hold NaN or inf: drop those episodes or policies first")
    counts = np.array([len(r) for r in rows])
    matrix = np.zeros((len(rows), counts.max()))
    for i, r in enumerate(rows):
        matrix[i, : len(r)] = r
    return matrix, counts


def tuning_curves(returns, policies, max_pulls, alpha, repeats, resamples, confidence, seed):
    """(curves of every repeat, mean curve, CI low, CI high): the bandit on one score matrix, with
    its own generator from `seed` (the command runs every group so, one generator each)."""
    episodes, counts = returns
    true_means = np.array([row[:n].mean() for row, n in zip(episodes, counts)])
    rng = np.random.default_rng(seed)
    curves, _, _ = ucb_curves(
        episodes, counts, true_means, policies, max_pulls, alpha, repeats, rng
    )
    low, high = bootstrap_ci(curves, confidence, resamples, rng)
    return curves, curves.mean(0), low, high


def bootstrap_bandit_trials(
    returns_array,
    num_subsample: int = 8,
    num_repeats: int = 1000,
    max_pulls: int = 200,
    ucb_alpha: float = 2.0,
    n_bootstraps: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """The released script's bandit on an array of returns (or scores), (policies, rollouts), or a
    list of one 1-D array per policy; the command's curve for a group is this function's on that
    group's score matrix, for the same seed.

        from unifloral_kit import bootstrap_bandit_trials
        out = bootstrap_bandit_trials(scores, num_subsample=8, num_repeats=1000, max_pulls=200)
        out["pulls"], out["estimated_bests_mean"], out["estimated_bests_ci_low"]

    Returns `pulls` (1..max_pulls) and, after each pull, the mean over repeats of the true mean of
    the arm UCB reports (`estimated_bests_mean`) with its bootstrap interval
    (`estimated_bests_ci_low`, `estimated_bests_ci_high`)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    if min(num_subsample, num_repeats, max_pulls, n_bootstraps) <= 0:
        raise ValueError("num_subsample, num_repeats, max_pulls and n_bootstraps must be positive")
    matrix = episode_matrix(returns_array)
    if len(matrix[1]) < num_subsample:
        warnings.warn(
            f"only {len(matrix[1])} policies (< num_subsample={num_subsample}): every bandit run "
            "uses all of them",
            stacklevel=2,
        )
    args = (num_subsample, max_pulls, ucb_alpha, num_repeats, n_bootstraps, confidence, seed)
    _, mean, low, high = tuning_curves(matrix, *args)
    return {
        "pulls": np.arange(1, max_pulls + 1),
        "estimated_bests_mean": mean,
        "estimated_bests_ci_low": low,
        "estimated_bests_ci_high": high,
    }


def load_groups(results_dir):
    """Records grouped by (algorithm, dataset, sweep group), read from their content."""
    records = defaultdict(list)
    for rec in iter_records(results_dir):
        records[(rec.meta["algorithm"], rec.meta["dataset"], rec.meta.get("group"))].append(rec)
    if not records:
        raise SystemExit(f"error: no result records under {results_dir}")
    return [
        Group(a, d, g, rs)
        for (a, d, g), rs in sorted(records.items(), key=lambda kv: tuple(map(str, kv[0])))
    ]


def safe_name(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def plot_curves(rows_by_dataset, out_dir: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for dataset, entries in rows_by_dataset.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        for group, mean, low, high in entries:
            pulls = np.arange(1, len(mean) + 1)
            ax.plot(pulls, mean, label=group.label)
            ax.fill_between(pulls, low, high, alpha=0.25)
        ax.set_xscale("log")
        ax.set_xlabel("number of online evaluations (episodes pulled)")
        ax.set_ylabel(entries[0][0].units)
        ax.set_title(f"{dataset}: UCB tuning budget")
        ax.legend()
        fig.tight_layout()
        paths.append(out_dir / f"tuning-{safe_name(dataset)}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def plot_summary(rows_by_dataset, out_dir: Path) -> Path:
    """The paper's main figure: one panel per dataset, one curve and band per method, log-scaled
    pulls, one legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted(rows_by_dataset)
    cols = min(3, len(datasets))
    rows = -(-len(datasets) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    labels = sorted({g.label for entries in rows_by_dataset.values() for g, *_ in entries})
    colours = {label: f"C{i}" for i, label in enumerate(labels)}  # CN wraps round the cycle
    for ax, dataset in zip(axes.flat, datasets):
        for group, mean, low, high in rows_by_dataset[dataset]:
            pulls = np.arange(1, len(mean) + 1)
            ax.plot(pulls, mean, color=colours[group.label], label=group.label)
            ax.fill_between(pulls, low, high, color=colours[group.label], alpha=0.25)
        ax.set_xscale("log")
        ax.set_title(dataset, fontsize=9)
        ax.set_xlabel("online evaluations (pulls)")
        ax.set_ylabel(rows_by_dataset[dataset][0][0].units)
    for ax in list(axes.flat)[len(datasets) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colours[label]) for label in labels]
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.02 * (len(labels) > 6), 1, 1))
    path = out_dir / "summary.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_summary_table(rows_by_dataset, out_dir: Path, pulls=(1, 10, 100), iqm=None) -> Path:
    """summary.md: score after 1, 10 and 100 pulls per method (rows) and dataset (columns), with its
    interval; the best mean of each column in bold. `iqm` ({pulls: {method: (est, lo, hi)}}) adds
    one column per budget: the interquartile mean over the datasets every method shares."""
    datasets = sorted(rows_by_dataset)
    labels = sorted({g.label for entries in rows_by_dataset.values() for g, *_ in entries})
    covered = {d: min(len(mean) for _, mean, _, _ in rows_by_dataset[d]) for d in datasets}
    columns = [(d, p) for d in datasets for p in pulls if p <= covered[d]]
    cells = {}
    for d, p in columns:
        for group, mean, low, high in rows_by_dataset[d]:
            cells[group.label, d, p] = (mean[p - 1], low[p - 1], high[p - 1])
    for p, by_method in (iqm or {}).items():
        columns.append(("IQM", p))
        cells.update({(label, "IQM", p): est for label, est in by_method.items()})
    lines = [
        "| method | " + " | ".join(f"{d} @ {p}" for d, p in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    best = {
        c: max(cells[(label, *c)][0] for label in labels if (label, *c) in cells) for c in columns
    }
    for label in labels:
        row = []
        for c in columns:
            if (label, *c) not in cells:
                row.append("")
                continue
            m, lo, hi = cells[(label, *c)]
            text = f"{m:.1f} [{lo:.1f}, {hi:.1f}]"
            row.append(f"**{text}**" if m == best[c] else text)
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    path = out_dir / "summary.md"
    note = (
        " IQM: interquartile mean over the shared datasets (rliable, stratified bootstrap)."
        if iqm
        else ""
    )
    path.write_text(
        "Score of the policy the UCB bandit picks after N pulls (mean [95% CI]); best per "
        "column in bold." + note + "\n\n" + "\n".join(lines) + "\n"
    )
    return path


def plot_ranked_policies(group: Group, out_dir: Path):
    """Each policy's mean, +-1 std band, min and max, sorted by mean: shows the distractors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = np.argsort(group.true_means)
    eps = [group.all_episodes[i] for i in order]
    mean, std = np.array([e.mean() for e in eps]), np.array([e.std() for e in eps])
    x = np.arange(len(eps))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.fill_between(x, mean - std, mean + std, alpha=0.3, label="mean +- std")
    ax.plot(x, mean, "o-", label="mean")
    ax.plot(x, [e.min() for e in eps], "v", label="min")
    ax.plot(x, [e.max() for e in eps], "^", label="max")
    ax.set_xlabel("policy (sorted by mean)")
    ax.set_ylabel(group.units)
    ax.set_title(f"{group.label} on {group.dataset}: {len(eps)} policies")
    ax.legend()
    fig.tight_layout()
    path = out_dir / f"policies-{safe_name(group.label)}-{safe_name(group.dataset)}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def print_aggregate(agg: dict):
    """The aggregates across datasets, one line per (method, budget), and the datasets left out."""
    for note in agg["notes"]:
        print(f"note: {note}")
    if not agg["estimates"]:
        return
    print(
        f"\nAcross {len(agg['datasets'])} dataset(s) ({', '.join(agg['datasets'])}); normalised "
        f"score, rliable stratified bootstrap:"
    )
    for p, by_method in agg["estimates"].items():
        for m, by_metric in by_method.items():
            print(
                f"  {m} @ {p} pulls: "
                + "; ".join(
                    f"{name} {e:.1f} [{lo:.1f}, {hi:.1f}]"
                    for name, (e, lo, hi) in by_metric.items()
                )
            )
        for (a, b), (e, lo, hi) in agg["improvement"][p].items():
            print(f"  P({a} > {b}) @ {p} pulls: {e:.2f} [{lo:.2f}, {hi:.2f}]")


def run(args: BanditArgs):
    if (
        min(args.repeats, args.policies, args.max_pulls, args.bootstrap) <= 0
        or not 0 < args.confidence < 1
    ):
        raise SystemExit(
            "error: --repeats, --policies, --max_pulls, --bootstrap must be positive; 0 < "
            "--confidence < 1"
        )
    out_dir = Path(args.out_dir or Path(args.results_dir) / "bandit")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, by_dataset, table, curves_by_key, normalised = [], defaultdict(list), [], {}, {}
    groups = load_groups(args.results_dir)
    print(
        f"[bandit] {len(groups)} group(s) under {args.results_dir} (algorithm, dataset, sweep "
        "group):"
    )
    for g in groups:
        print(
            f"  {g.label} on {g.dataset}: {len(g.counts)} policies ({g.diverged} diverged, "
            f"included); arguments that vary: {', '.join(g.varying) or 'none'}"
        )
    for g in groups:
        if len(g.counts) < args.policies:
            print(
                f"warning: {g.label} on {g.dataset}: only {len(g.counts)} policies (< "
                f"K={args.policies}); "
                f"every bandit run uses all of them",
                file=sys.stderr,
            )
        settings = (args.policies, args.max_pulls, args.ucb_alpha, args.repeats, args.bootstrap)
        # each group with a generator of its own from the seed: bootstrap_bandit_trials' curve
        matrix = (g.episodes, g.counts)
        curves, mean, low, high = tuning_curves(matrix, *settings, args.confidence, args.seed)
        curves_by_key[g.label, g.dataset], normalised[g.label, g.dataset] = curves, g.normalised
        by_dataset[g.dataset].append((g, mean, low, high))
        rows += [
            (g.algorithm, g.group, g.dataset, t + 1, mean[t], low[t], high[t], g.units)
            for t in range(args.max_pulls)
        ]
        at = [p for p in TABLE_PULLS if p < args.max_pulls] + [args.max_pulls]
        table.append((g, len(g.counts), [(p, mean[p - 1], low[p - 1], high[p - 1]) for p in at]))
        if args.plots:
            plot_ranked_policies(g, out_dir)
    csv_path = out_dir / "tuning_curves.csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["algorithm", "group", "dataset", "pulls", "mean", "ci_low", "ci_high", "units"]
        )
        writer.writerows(rows)
    plots = (
        (plot_curves(by_dataset, out_dir) + [plot_summary(by_dataset, out_dir)])
        if args.plots
        else []
    )
    budgets = sorted({p for p in args.aggregate_pulls if 0 < p <= args.max_pulls})
    agg = aggregate(
        curves_by_key,
        normalised,
        budgets,
        out_dir,
        args.bootstrap,
        args.confidence,
        args.seed,
        args.plots,
    )
    iqm = {
        p: {m: est["IQM"] for m, est in by_method.items()}
        for p, by_method in agg["estimates"].items()
    }
    summary = write_summary_table(by_dataset, out_dir, iqm=iqm)
    print(
        f"UCB tuning budget: {args.repeats} repeats, K={args.policies}, alpha={args.ucb_alpha}, "
        f"{100 * args.confidence:g}% bootstrap CI"
    )
    for g, n, entries in table:
        print(f"\n{g.label} on {g.dataset} ({n} policies; {g.units})")
        print("  " + "  ".join(f"{'N=' + str(p):>20}" for p, *_ in entries))
        print("  " + "  ".join(f"{m:7.1f} [{lo:5.1f},{hi:5.1f}]" for _, m, lo, hi in entries))
    print_aggregate(agg)
    print(
        f"\nCSV: {csv_path}\ntable: {summary}"
        + "".join(f"\nplot: {p}" for p in plots)
        + "".join(f"\naggregate: {p}" for p in agg["paths"])
    )
    return csv_path


if __name__ == "__main__":
    run(tyro.cli(BanditArgs, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
