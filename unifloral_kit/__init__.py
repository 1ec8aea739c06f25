"""unifloral's tools around the method files in algorithms/: the sweep runner (sweep), the UCB bandit and its
aggregates (bandit, aggregate), result records (records), replay and video (replay), local Minari datasets
(datasets.build) and the shared-block copy tool (shared_blocks). The method files import none of it; they run
the dataset builder as a program to make the embedded default dataset on first use."""
