"""Local Minari datasets: SAC behaviour policies (sac), the builder (build), the embedded default's
weights."""
