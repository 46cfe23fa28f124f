"""The fixed train/val/test split of a data set (the file helpers live in `model.io`)."""

import numpy as np


def split_indices(count: int, seed: int, fractions=(0.8, 0.1, 0.1)) -> dict[str, np.ndarray]:
    """Fixed train/val/test split of range(count) by seed."""
    order = np.random.default_rng(seed).permutation(count)
    n_train = round(fractions[0] * count)
    n_val = round(fractions[1] * count)
    return {
        "train": np.sort(order[:n_train]),
        "val": np.sort(order[n_train:n_train + n_val]),
        "test": np.sort(order[n_train + n_val:]),
    }
