"""What every stage of the pipeline shares: errors, atomic writes, locks, signals and parsing."""
