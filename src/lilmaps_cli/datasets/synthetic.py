"""``synthetic[:NAME]``: the built-in procedural apartments as a :class:`SceneSource`.

NAME is a preset (``apartment`` — the default —, ``studio``, ``large-house``), ``random``
(a random layout drawn from ``--seed``) or ``random-N`` (the random layout number N).
Presets are fixed layouts: ``--seed`` varies only the trajectory (waypoint jitter, turn
directions), the ground-truth sampling and the semantic noise, so runs with different seeds
map the same apartment.

Frames are ray-cast lazily along a collision-free tour of every room at 1.5 m camera
height (:mod:`lilmaps_cli.scenes.trajectory`); the stored semantic images carry the
simulator's edge errors (:mod:`lilmaps_cli.scenes.semnoise`, ``--sem-noise``, default 0.1)
while depth, RGB and the ground-truth points are exact. Labels are the mpcat40 classes that
occur, in mpcat40 order, named in natural text (``"tv monitor"``); the raw mpcat40 names and
indices go into the dataset's ``extra``.

The dataset's world frame is the scene's design frame moved by :data:`WORLD_OFFSET`. The
design puts large planes on round coordinates: the floor at z = 0 and the ceiling at
2.6 m hold a third of the apartment's GT points, and table and bed tops lie at 0.55, 0.75,
0.9 m. On a multiple of the 5 cm voxel, a plane's back-projected points fall on either side
of a voxel face by the last bit of the depth's rounding, which the ray caster's SIMD path
decides: a map's coverage of those GT points then moves by up to 12 points when the depth
moves by 0.3 micrometres, and two machines' tables can differ. Moved by 12.3 mm on each axis,
every plane on a 5 mm grid lies at least 2.3 mm from a voxel face of every level (5, 10,
20 cm), far beyond rounding. The tour and the GT are computed in the design frame and moved
with it, so it is the same tour.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from ..config import PrepareOptions
from ..errors import LilmapsError
from ..geometry import OFF_GRID_OFFSET, camera_matrix
from ..scenes.apartment import SyntheticScene, build_apartment
from ..scenes.presets import PRESET_NAMES
from .source import SceneSource
from .source_options import SyntheticOptions
from .store import Frame

DEFAULT_FRAMES = 300
#: metres: the dataset's world frame = the scene's design frame + this (module docstring)
WORLD_OFFSET = np.array(OFF_GRID_OFFSET)


def in_current_world_frame(extra: Mapping[str, Any]) -> bool:
    """A prepared synthetic dataset (its ``extra``) lies in today's world frame, off the
    voxel grid: one prepared before :data:`WORLD_OFFSET` is to be prepared again."""
    return extra.get("world_offset") == WORLD_OFFSET.tolist()


def check_options(opts: PrepareOptions) -> None:
    if opts.width <= 0 or opts.height <= 0:
        raise LilmapsError(f"resolution must be positive, got {opts.width}x{opts.height}",
                           field="resolution")
    if opts.frames is not None and opts.frames <= 0:
        raise LilmapsError(f"--frames must be positive, got {opts.frames}", field="frames")
    if not opts.density > 0:
        raise LilmapsError(f"--density must be positive, got {opts.density}", field="density")
    if not 0.0 <= opts.sem_noise <= 1.0:
        raise LilmapsError(f"--sem-noise must be within 0..1, got {opts.sem_noise}",
                           field="sem_noise")
    if not 0.0 <= opts.sem_segment_noise <= 1.0:
        raise LilmapsError("--sem-segment-noise must be within 0..1, got "
                           f"{opts.sem_segment_noise}", field="sem_segment_noise")


def synthetic_scene(name: str | None, seed: int) -> SyntheticScene:
    try:
        return build_apartment(name, seed)
    except (KeyError, ValueError):
        raise LilmapsError(f"unknown synthetic scene {name!r} (expected one of "
                           f"{', '.join(PRESET_NAMES)}, random-N)") from None


def load_synthetic_source(name: str | None, opts: PrepareOptions) -> SceneSource:
    """The synthetic scene ``name`` (None = ``apartment``) rendered with ``opts``."""
    from ..scenes.render import MeshRenderer
    from ..scenes.sampling import sample_surface_points
    from ..scenes.semnoise import simulate_semantic_errors
    from ..scenes.trajectory import generate_trajectory

    check_options(opts)
    scene = synthetic_scene(name, opts.seed)
    n = int(opts.frames) if opts.frames is not None else DEFAULT_FRAMES
    height = float(opts.source_options(SyntheticOptions).camera_height)
    intr = camera_matrix(opts.width, opts.height, opts.hfov_deg, opts.intrinsics)
    poses = generate_trajectory(scene.mesh, n, opts.seed, camera_height=height,
                                waypoints=np.array([r.viewpoint for r in scene.rooms]),
                                start=scene.start)
    points, labels = sample_surface_points(scene.mesh, opts.density, opts.seed)
    # off the voxel grid (module docstring): the mesh, the tour and the GT moved alike
    mesh = replace(scene.mesh, vertices=scene.mesh.vertices + WORLD_OFFSET)
    poses = np.array(poses, np.float64)
    poses[:, :3, 3] += WORLD_OFFSET
    points = (points.astype(np.float64) + WORLD_OFFSET).astype(points.dtype)
    width, hgt, with_rgb = opts.width, opts.height, opts.with_rgb
    noise, seed = float(opts.sem_noise), int(opts.seed)
    segment_noise = float(opts.sem_segment_noise)

    def frames() -> Iterator[Frame]:
        renderer = MeshRenderer(mesh)
        for k, pose in enumerate(poses):
            view = renderer.render(pose, intr, width, hgt, with_rgb=with_rgb)
            sem = simulate_semantic_errors(view.semantic, view.depth, edge_fraction=noise,
                                           segment_rate=segment_noise, seed=seed, frame=k)
            yield Frame(index=k, pose=pose, depth=view.depth, semantic=sem,
                        rgb=view.rgb if with_rgb else None)

    extra = {
        "reader": "synthetic",
        "scene": scene.name,
        "layout_seed": scene.layout_seed,
        "seed": seed,
        "label_source": "mpcat40",
        "mpcat40_names": scene.mpcat40_names,
        "mpcat40_ids": scene.mpcat40_ids,
        "sem_noise": noise,
        "sem_segment_noise": segment_noise,
        "density": float(opts.density),
        "camera_height": height,
        "world_offset": WORLD_OFFSET.tolist(),
        "rooms": [{"name": r.name, "kind": r.kind,
                   "lo": (r.lo + WORLD_OFFSET[:2]).round(4).tolist(),
                   "hi": (r.hi + WORLD_OFFSET[:2]).round(4).tolist()} for r in scene.rooms],
        "mesh_faces": mesh.n_faces,
    }
    return SceneSource(
        spec=f"synthetic:{scene.name}", label_names=list(mesh.label_names),
        gt_points=points, gt_labels=labels, intrinsics=intr, width=width, height=hgt,
        n_frames=len(poses), frames=frames, has_semantic=True, has_rgb=with_rgb, extra=extra)
