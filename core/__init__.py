"""What every stage of the pipeline shares: errors, atomic writes, locks, signals, parsing and
settings differences."""
