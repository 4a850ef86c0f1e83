"""A DieCastCloud-like dataset in memory: parts on a fixture, scanned along a robot path, consecutive-view pairs.

Frames: `world` is the robot base; the part sits on a fixture at `T_world_part`; the scanner is mounted on the
robot's tool flange at the hand-eye calibration `T_tcp_sensor`, so T_world_sensor = T_world_tcp @ T_tcp_sensor.
The robot reports T_world_tcp with the noise of a real robot (repeatability plus a small absolute error);
the true poses are kept for ground truth. Everything is a pure function of (config, part index).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from registration import se3
from registration.synthetic.config import SynthConfig
from registration.synthetic.parts import PartMesh, make_part, random_size_mm
from registration.synthetic.scanner import PartScanner, View


@dataclass
class SynthView:
    """One scan with its true and its robot-reported pose."""

    view: View  # points in the sensor frame, view.T_world_sensor the true pose
    T_world_tcp: np.ndarray  # as the robot reports it (noisy)
    stamp_ns: int


@dataclass
class SynthPair:
    """Consecutive views (target = k, source = k + 1) with the true T_target_source and measured overlap."""

    target: int
    source: int
    T_target_source: np.ndarray
    overlap: float


@dataclass
class SynthPart:
    """Everything generated for one part."""

    index: int
    part_id: str  # also the part serial in the inbox
    split: str  # "train" or "test"
    part: PartMesh
    T_world_part: np.ndarray
    T_tcp_sensor: np.ndarray
    views: list[SynthView]
    pairs: list[SynthPair]


def hand_eye(config: SynthConfig) -> np.ndarray:
    """T_tcp_sensor from the config's offset and roll/pitch/yaw."""
    r, p, y = config.hand_eye_rpy_deg
    return se3.make_T(se3.rot_z(y) @ se3.rot_y(p) @ se3.rot_x(r), config.hand_eye_offset_mm)


def split_of(config: SynthConfig, index: int) -> str:
    """Stratified split: within each family every part takes its turn, so each family gets test_fraction."""
    j = index // len(config.families)
    f = config.test_fraction
    return "test" if math.floor((j + 1) * f + 0.5) > math.floor(j * f + 0.5) else "train"


def part_serial(config: SynthConfig, index: int) -> str:
    return f"SYN{config.seed}-{index:05d}"


def robot_noise(config: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """A small random rigid error in the TCP frame: what the robot reports = truth @ this."""
    omega = rng.normal(0.0, math.radians(config.robot_rotation_noise_deg), 3)
    return se3.make_T(se3.exp_so3(omega), rng.normal(0.0, config.robot_translation_noise_mm, 3))


def synth_part(config: SynthConfig, index: int, base_stamp_ns: int = 1_765_000_000_000_000_000) -> SynthPart:
    """Generate part `index` of the dataset: mesh, fixture pose, K views along a robot path, pairs (k, k+1)."""
    rng = np.random.default_rng([int(config.seed), int(index)])
    family = config.families[index % len(config.families)]
    size = random_size_mm(rng, config.size_range_mm) * float(rng.uniform(*config.scale_range))
    part = make_part(family, int(rng.integers(2**31)), size)
    ps = PartScanner(part, config.scanner, rng)
    views = [ps.scan(ps.random_pose(rng), rng)]
    overlaps = []
    for _ in range(config.views - 1):
        view, ov, _, _ = ps.next_view(views[-1], rng, config.scanner.view_step_deg, config.min_overlap)
        views.append(view)
        overlaps.append(ov)
    # The part on its fixture in front of the robot, turned about the vertical.
    dist = rng.uniform(*config.fixture_distance_mm)
    az = rng.uniform(-math.pi / 3, math.pi / 3)
    T_world_part = se3.make_T(se3.rot_z(rng.uniform(-180, 180)), [dist * math.cos(az), dist * math.sin(az), 400.0])
    T_tcp_sensor = hand_eye(config)
    out_views = []
    stamp0 = base_stamp_ns + index * int(config.views * config.scan_interval_s * 1e9 * 2)
    for k, v in enumerate(views):
        T_world_sensor = T_world_part @ v.T_world_sensor  # the scanner simulator's world is the part frame
        true_tcp = T_world_sensor @ se3.invert(T_tcp_sensor)
        v = View(v.points, T_world_sensor, v.clean_points, v.outlier, v.normals)
        stamp = stamp0 + int(k * config.scan_interval_s * 1e9)
        out_views.append(SynthView(view=v, T_world_tcp=true_tcp @ robot_noise(config, rng), stamp_ns=stamp))
    pairs = [
        SynthPair(
            target=k,
            source=k + 1,
            T_target_source=se3.invert(out_views[k].view.T_world_sensor) @ out_views[k + 1].view.T_world_sensor,
            overlap=overlaps[k],
        )
        for k in range(len(views) - 1)
    ]
    return SynthPart(
        index=index,
        part_id=part_serial(config, index),
        split=split_of(config, index),
        part=part,
        T_world_part=T_world_part,
        T_tcp_sensor=T_tcp_sensor,
        views=out_views,
        pairs=pairs,
    )
