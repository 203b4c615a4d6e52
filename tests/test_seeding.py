"""The one seeding place: every generator it seeds follows the seed, and a captured state puts
each generator back where it was."""

from __future__ import annotations

import random

import numpy as np
import torch

from geodt.train.seeding import (
    numpy_global_state,
    restore_rng_state,
    rng_state,
    seed_everything,
    set_numpy_global_state,
)


def draws(sampler: np.random.Generator) -> tuple[float, float, float, float]:
    """One value from each generator: Python's, NumPy's global, torch's, the sampler."""
    return (random.random(), float(np.random.random()), float(torch.rand(1)),
            float(sampler.random()))


def test_each_generator_follows_the_seed() -> None:
    first = draws(seed_everything(1))
    again = draws(seed_everything(1))
    other = draws(seed_everything(2))
    assert first == again
    assert all(a != b for a, b in zip(first, other, strict=True))  # every one of the four


def test_the_sampler_is_seeded_from_the_seed_and_numpy_from_its_low_32_bits() -> None:
    assert seed_everything(5).random() == np.random.default_rng(5).random()
    seed_everything(2**32 + 3)
    wrapped = np.random.random()
    np.random.seed(3)
    assert wrapped == np.random.random()


def test_a_captured_state_resumes_every_generator_exactly() -> None:
    sampler = seed_everything(0)
    draws(sampler)
    state = rng_state(sampler)
    expected = draws(sampler)
    seed_everything(99)
    other = np.random.default_rng(7)
    restore_rng_state(state, other)
    assert draws(other) == expected


def test_numpys_global_state_is_plain_values_and_comes_back_mid_stream() -> None:
    np.random.seed(4)
    np.random.random(3)
    np.random.standard_normal()  # leaves a cached Gaussian in the state
    state = numpy_global_state()
    assert all(isinstance(v, int) for v in state["state"]["key"])
    assert isinstance(state["state"]["pos"], int) and state["state"]["pos"] > 0
    expected = np.random.random(5)
    np.random.seed(0)
    set_numpy_global_state(state)
    assert np.array_equal(np.random.random(5), expected)
