"""The one bound on seeds every stage shares."""

# NumPy's legacy seeding (which SB3 and gymnasium's envs use) and its global generator take
# 32-bit seeds: collection, training and evaluation all accept seeds 0..MAX_SEED.
MAX_SEED = 2**32 - 1
