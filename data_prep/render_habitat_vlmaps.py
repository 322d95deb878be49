#!/usr/bin/env python3
"""Render a VLMaps-format sequence of a Matterport3D scene with habitat-sim.

For users WITH habitat-sim (not run in CI; lilmaps itself never imports habitat_sim). Writes
the VLMaps master-branch layout that ``lilmaps prepare vlmaps:OUT`` reads::

    OUT/rgb/000000.png        RGB, 8 bit
    OUT/depth/000000.npy      float32 metres (Habitat depth sensor: z-depth)
    OUT/semantic/000000.npy   int32 mpcat40 class ids (Habitat instance ids mapped through
                              the scene's semantic annotation; 0 = void)
    OUT/poses.txt             one line per frame: px py pz qx qy qz qw, the agent BASE pose in
                              Habitat's world (y up, -z forward); the sensors sit
                              --camera-height (1.5 m) above the base

The trajectory is either replayed from ``--poses`` (a VLMaps ``poses.txt``) or generated on
the navmesh: shortest paths between random navigable points on the start's floor, walked in
0.1 m steps facing the direction of travel, with a full look-around turn every few waypoints
(like a teleoperated robot).

Example::

    python data_prep/render_habitat_vlmaps.py \
        --scene data/scene_datasets/mp3d/5LpN3gDmAk7/5LpN3gDmAk7.glb \
        --dataset-config data/scene_datasets/mp3d/mp3d.scene_dataset_config.json \
        --out data/vlmaps/5LpN3gDmAk7_1 --frames 1000 --width 1080 --height 720
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", required=True, help="Matterport3D scene .glb (habitat mp3d)")
    p.add_argument("--dataset-config", default=None,
                   help="mp3d.scene_dataset_config.json (enables the semantic annotations)")
    p.add_argument("--out", required=True, type=Path, help="output sequence folder")
    p.add_argument("--poses", type=Path, default=None,
                   help="replay this poses.txt (px py pz qx qy qz qw per line) instead of "
                        "generating a trajectory")
    p.add_argument("--frames", type=int, default=1000, help="frames to generate")
    p.add_argument("--width", type=int, default=1080)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view (deg)")
    p.add_argument("--camera-height", type=float, default=1.5)
    p.add_argument("--step", type=float, default=0.1, help="metres per frame when walking")
    p.add_argument("--turn", type=float, default=10.0, help="degrees per frame when turning")
    p.add_argument("--look-around-every", type=int, default=3,
                   help="turn a full circle at every n-th waypoint (0 = never)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gpu", type=int, default=0)
    return p.parse_args(argv)


def yaw_quaternion(yaw: float) -> np.ndarray:
    """xyzw quaternion of a rotation by ``yaw`` about Habitat's +y (up) axis."""
    return np.array([0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])


def heading(direction: np.ndarray) -> float:
    """Yaw that turns the agent's forward (-z) onto the horizontal ``direction`` (x, _, z)."""
    return math.atan2(-float(direction[0]), -float(direction[2]))


def generate_trajectory(sim, habitat_sim, n_frames: int, step: float, turn_deg: float,
                        look_every: int, rng: np.random.Generator) -> np.ndarray:
    """(n_frames, 7) base poses walking shortest paths on the navmesh of the start's floor."""
    pf = sim.pathfinder
    if not pf.is_loaded:
        raise SystemExit("the scene has no navmesh: habitat-sim needs <scene>.navmesh")
    pf.seed(int(rng.integers(1 << 31)))
    pos = np.asarray(pf.get_random_navigable_point(), np.float64)
    yaw = float(rng.uniform(-math.pi, math.pi))
    rows: list[np.ndarray] = []
    turn = math.radians(turn_deg)
    waypoint = 0

    def record(p: np.ndarray, y: float) -> None:
        rows.append(np.concatenate([p, yaw_quaternion(y)]))

    tries = 0
    while len(rows) < n_frames:
        goal = np.asarray(pf.get_random_navigable_point(), np.float64)
        tries += 1
        if abs(goal[1] - pos[1]) > 0.5 and tries < 1000:
            continue  # stay on the start's floor
        path = habitat_sim.ShortestPath()
        path.requested_start, path.requested_end = pos, goal
        if not pf.find_path(path) or not np.isfinite(path.geodesic_distance) \
                or path.geodesic_distance < 1.0:
            continue
        for a, b in zip(path.points[:-1], path.points[1:], strict=False):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            seg = b - a
            length = float(np.linalg.norm(seg[[0, 2]]))
            if length < 1e-6:
                continue
            target = heading(seg)
            while abs((target - yaw + math.pi) % (2 * math.pi) - math.pi) > turn:
                yaw += math.copysign(turn, (target - yaw + math.pi) % (2 * math.pi) - math.pi)
                record(a, yaw)
            yaw = target
            for t in np.arange(0.0, length, step):
                record(a + seg * (t / length), yaw)
            pos = b
            waypoint += 1
            if look_every and waypoint % look_every == 0:
                for k in range(int(round(2 * math.pi / turn))):
                    record(pos, yaw + k * turn)
            if len(rows) >= n_frames:
                break
    return np.stack(rows[:n_frames])


def make_simulator(habitat_sim, args: argparse.Namespace):
    sim_cfg = habitat_sim.SimulatorConfiguration()
    sim_cfg.gpu_device_id = args.gpu
    sim_cfg.scene_id = str(args.scene)
    if args.dataset_config:
        sim_cfg.scene_dataset_config_file = str(args.dataset_config)
    sim_cfg.enable_physics = False
    sensors = []
    for uuid, kind in (("color_sensor", habitat_sim.SensorType.COLOR),
                       ("depth_sensor", habitat_sim.SensorType.DEPTH),
                       ("semantic_sensor", habitat_sim.SensorType.SEMANTIC)):
        spec = habitat_sim.CameraSensorSpec()
        spec.uuid = uuid
        spec.sensor_type = kind
        spec.resolution = [args.height, args.width]
        spec.position = [0.0, args.camera_height, 0.0]
        spec.hfov = args.hfov
        spec.sensor_subtype = habitat_sim.SensorSubType.PINHOLE
        sensors.append(spec)
    agent_cfg = habitat_sim.agent.AgentConfiguration()
    agent_cfg.sensor_specifications = sensors
    return habitat_sim.Simulator(habitat_sim.Configuration(sim_cfg, [agent_cfg]))


def instance_to_class(sim) -> dict[int, tuple[int, str]]:
    """Habitat instance id -> (mpcat40 index, name), as VLMaps' ``get_obj2cls_dict``."""
    out: dict[int, tuple[int, str]] = {}
    for obj in sim.semantic_scene.objects:
        if obj is None or obj.category is None:
            continue
        out[int(obj.id.split("_")[-1])] = (int(obj.category.index()), obj.category.name())
    return out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        import habitat_sim
        from habitat_sim.utils.common import quat_from_coeffs
    except ImportError:
        sys.stderr.write(
            "error: this script needs habitat-sim (https://github.com/facebookresearch/"
            "habitat-sim), e.g. `conda install habitat-sim headless -c conda-forge -c "
            "aihabitat`; lilmaps itself does not need it.\n")
        return 2
    import cv2  # opencv-python-headless, a lilmaps dependency

    rng = np.random.default_rng(args.seed)
    sim = make_simulator(habitat_sim, args)
    try:
        obj2cls = instance_to_class(sim)
        if args.poses is not None:
            poses = np.loadtxt(args.poses, ndmin=2)
            if poses.shape[1] != 7:
                raise SystemExit(f"{args.poses}: expected 7 numbers per line")
        else:
            poses = generate_trajectory(sim, habitat_sim, args.frames, args.step, args.turn,
                                        args.look_around_every, rng)
        out: Path = args.out
        for d in ("rgb", "depth", "semantic"):
            (out / d).mkdir(parents=True, exist_ok=True)
        lut_ids = np.array(sorted(obj2cls), np.int64)
        lut_cls = np.array([max(obj2cls[i][0], 0) for i in lut_ids], np.int32)
        agent = sim.initialize_agent(0)
        for i, row in enumerate(poses):
            state = habitat_sim.AgentState()
            state.position = row[:3].astype(np.float32)
            state.rotation = quat_from_coeffs(row[3:7])
            agent.set_state(state, reset_sensors=True)
            obs = sim.get_sensor_observations()
            rgb = np.ascontiguousarray(np.asarray(obs["color_sensor"])[:, :, :3])
            cv2.imwrite(str(out / "rgb" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            np.save(out / "depth" / f"{i:06d}.npy",
                    np.asarray(obs["depth_sensor"], np.float32))
            inst = np.asarray(obs["semantic_sensor"]).astype(np.int64)
            cls = np.zeros(inst.shape, np.int32)
            if len(lut_ids):
                pos = np.clip(np.searchsorted(lut_ids, inst), 0, len(lut_ids) - 1)
                hit = lut_ids[pos] == inst
                cls[hit] = lut_cls[pos[hit]]
            np.save(out / "semantic" / f"{i:06d}.npy", cls)
            if i % 100 == 0:
                print(f"frame {i}/{len(poses)}", flush=True)
        (out / "poses.txt").write_text(
            "\n".join("\t".join(f"{x:.8f}" for x in row) for row in poses) + "\n")
        print(f"wrote {len(poses)} frames to {out}")
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
