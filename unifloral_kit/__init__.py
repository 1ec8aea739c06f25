"""unifloral's package around the method files in algorithms/: the dataset loader (data) and the
record writer and reader (records) the method files call; the runner (run); the sweep runner
(sweep), the UCB bandit and its aggregates (bandit, aggregate), replay and video (replay), local
Minari datasets (datasets.build) and the shared-block copy tool (shared_blocks).

The evaluation protocol from Python (imported on first use, so that the method files, which import
the dataset loader, do not pay for the bandit's imports):

    from unifloral_kit import bootstrap_bandit_trials, load_results_dataframe
"""

__all__ = ["bootstrap_bandit_trials", "load_results_dataframe"]


def __getattr__(name: str):
    if name == "bootstrap_bandit_trials":
        from unifloral_kit.bandit import bootstrap_bandit_trials

        return bootstrap_bandit_trials
    if name == "load_results_dataframe":
        from unifloral_kit.records import load_results_dataframe

        return load_results_dataframe
    raise AttributeError(f"module 'unifloral_kit' has no attribute {name!r}")
