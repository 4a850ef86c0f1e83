"""Fixtures more than one test module uses."""

from __future__ import annotations

import pytest

from registration import se3


@pytest.fixture(scope="session")
def gearbox_pair_on_one_face():
    """`make demo`'s production day 2026-12-14 (seed 0), gearbox housing SYN39964-00000, views 2 -> 1 at 20k points:
    an overlap that is mostly one face, so point-to-plane holds only four of the six degrees of freedom there.
    Returns (source, target, T_target_source truth, the robot's T_target_source)."""
    from registration.synthetic.config import ScannerConfig, SynthConfig
    from registration.synthetic.dataset import synth_part

    cfg = SynthConfig(parts=3, views=3, seed=39_964, scanner=ScannerConfig(n_points=20_000, noise_mm=0.05))
    sp = synth_part(cfg, 0)
    target, source = sp.views[1], sp.views[2]

    def robot(v):
        return v.T_world_tcp @ sp.T_tcp_sensor

    prior = se3.invert(robot(target)) @ robot(source)
    return source.view.points, target.view.points, sp.pairs[1].T_target_source, prior
