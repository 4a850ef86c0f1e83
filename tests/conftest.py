"""Fixtures more than one test module uses."""

from __future__ import annotations

import pytest

from registration import se3


def demo_gearbox_pair(seed: int, k: int = 1, part: int = 0):
    """`make demo`'s gearbox housing (part 0 of a day's seed, 3 parts x 3 views at 20k points), views k + 1 -> k:
    overlaps that are mostly one face, so point-to-plane holds only four of the six degrees of freedom there.
    Returns (source, target, T_target_source truth, the robot's T_target_source). `part`: another of the day's parts."""
    from registration.synthetic.config import ScannerConfig, SynthConfig
    from registration.synthetic.dataset import synth_part

    cfg = SynthConfig(parts=3, views=3, seed=seed, scanner=ScannerConfig(n_points=20_000, noise_mm=0.05))
    sp = synth_part(cfg, part)
    target, source = sp.views[k], sp.views[k + 1]

    def robot(v):
        return v.T_world_tcp @ sp.T_tcp_sensor

    prior = se3.invert(robot(target)) @ robot(source)
    return source.view.points, target.view.points, sp.pairs[k].T_target_source, prior


@pytest.fixture(scope="session")
def gearbox_pair_the_polish_moves_far():
    """The held-out production day 2026-12-10 (seed 1): SYN139960-00000, views 2 -> 1."""
    return demo_gearbox_pair(139_960)


@pytest.fixture(scope="session")
def bracket_pair_the_polish_moves_off_icp():
    """The held-out production day 2026-12-08 (seed 2): SYN239958-00002 (a bracket), views 2 -> 1, where ICP ends
    3 um off and the polish moves the fused pose 0.42 mm to 0.20 mm off."""
    return demo_gearbox_pair(239_958, k=1, part=2)


@pytest.fixture(scope="session")
def gearbox_pair_whose_channels_fit_alike():
    """The production day 2026-12-16 (seed 0): SYN39966-00000, views 2 -> 1, where ICP ends 0.025 mm off and NDT
    0.64 mm, 1.2 mm apart with residuals 1.06 % apart."""
    return demo_gearbox_pair(39_966)


@pytest.fixture(scope="session")
def gearbox_pair_on_one_face():
    """The production day 2026-12-14 (seed 0): SYN39964-00000, views 2 -> 1."""
    return demo_gearbox_pair(39_964)


@pytest.fixture(scope="session")
def gearbox_pair_the_verifier_slides():
    """The production day 2026-12-18 (seed 0): SYN39968-00000, views 2 -> 1, where the coarse verifier's short ICP
    slides even the exact truth 14.5 mm along the face."""
    return demo_gearbox_pair(39_968)


@pytest.fixture(scope="session")
def gearbox_pair_the_rescore_slides():
    """The held-out production day 2026-11-23 (seed 1): SYN139943-00000, views 2 -> 1, where the finalists' finer
    re-score slides the robot pose (kept as given by the verification) 6.5 mm along the face."""
    return demo_gearbox_pair(139_943)


@pytest.fixture(scope="session")
def bracket_pair_a_slide_outfits_at_the_voxel():
    """The production day 2026-11-23 (seed 0): SYN39943-00002 (a bracket), views 1 -> 0, a small overlap where a pose
    20 mm along a face out-fits the robot pose at the verifier's voxel but not at a point spacing."""
    return demo_gearbox_pair(39_943, k=0, part=2)


@pytest.fixture(scope="session")
def bracket_pair_neither_channel_calls_converged():
    """The production day 2026-11-27 (seed 0): SYN39947-00002 (a bracket), views 1 -> 0, where ICP's residual test
    and NDT's fitness test both fail on poses within 0.01 mm of the truth."""
    return demo_gearbox_pair(39_947, k=0, part=2)


@pytest.fixture(scope="session")
def pump_pair_whose_prior_verification_turns():
    """The held-out production day 2026-12-03 (seed 2): SYN239953-00001 (a pump body), views 1 -> 0, where the coarse
    verifier's short ICP turns the robot pose (0.05 deg off) 25 deg."""
    return demo_gearbox_pair(239_953, k=0, part=1)


@pytest.fixture(scope="session")
def pump_pair_a_rescue_turns_away():
    """The production day 2026-11-04 (seed 0): SYN39924-00001 (a pump body), views 2 -> 1, where the verification
    turns the robot pose 25 deg about the bore and the rescue finds a pose 60 deg off that pairs more."""
    return demo_gearbox_pair(39_924, k=1, part=1)


@pytest.fixture(scope="session")
def pump_pair_both_channels_turn_off_the_robot_pose():
    """The production day 2026-11-15 (seed 0): SYN39935-00001 (a pump body, 4 mm point spacing), views 2 -> 1, where
    the verification turns the robot pose 24 deg about the bore and, from the pose held as given, ICP and NDT turn
    11 and 14 deg."""
    return demo_gearbox_pair(39_935, k=1, part=1)


@pytest.fixture(scope="session")
def gearbox_pair_icp_slides_unsettled():
    """The production day 2026-11-26 (seed 0): SYN39946-00000, views 1 -> 0, whose ICP's finest level still slides
    after its 60 iterations (ICP 0.17 mm GT RMS off, NDT 0.09) while every level tests well held (1.75e-3)."""
    return demo_gearbox_pair(39_946, 0)
