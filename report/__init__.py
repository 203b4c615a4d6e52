"""Reports: normalization, seed aggregation, the paper's tables and figures, from eval files."""
