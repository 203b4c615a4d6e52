"""Moving averages and the sweep plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collect.curves import moving_average


def test_moving_average_by_hand() -> None:
    values = np.array([1.0, 3.0, 5.0, 7.0])
    assert np.allclose(moving_average(values, 2), [1.0, 2.0, 4.0, 6.0])
    assert np.allclose(moving_average(values, 10), [1.0, 2.0, 3.0, 4.0])


def test_plot_from_a_sweep(tmp_path: Path) -> None:
    from collect.curves import plot_sweep
    from collect.job import PPOSettings
    from collect.sweep import SweepSpec, run_sweep

    spec = SweepSpec(robot="ball", task="run", out=tmp_path, thresholds=[5.0], steps=400,
                     n_envs=1, ppo=PPOSettings(n_steps=100, batch_size=100, n_epochs=1))
    png = plot_sweep(run_sweep(spec).dataset, tmp_path / "c.png", window=2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
