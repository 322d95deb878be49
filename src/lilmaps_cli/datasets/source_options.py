"""The typed options of each dataset source (``lilmaps prepare``): one dataclass per
reader, set from the CLI's reader flags (``--mesh``, ``--category-mapping``,
``--label-names``) and ``--source-option KEY=VALUE``, and handed to the reader as
``PrepareOptions.source``. What every source shares (resolution, field of view or
``--intrinsics``, frames, density, ...) stays in :class:`~lilmaps_cli.config.PrepareOptions`.
"""

from __future__ import annotations

from dataclasses import dataclass

#: camera height above the floor of generated trajectories and of VLMaps' robot, metres
CAMERA_HEIGHT = 1.5


@dataclass
class SyntheticOptions:
    camera_height: float = CAMERA_HEIGHT  # metres above the floor


@dataclass
class VlmapsOptions:
    mesh: str | None = None  # Matterport3D house_segmentations/<scene>.ply (default: found)
    category_mapping: str | None = None  # Matterport3D category_mapping.tsv
    semantic: bool = True  # False: ignore the sequence's semantic/ folder
    semantic_ids: str | None = None  # "class" | "instance" (None: decided from the data)
    obj2cls: str | None = None  # instance -> class mapping file (default: the sequence's)
    rot_type: str | None = None  # pose quaternion order (None: decided from the data)
    camera_height: float = CAMERA_HEIGHT  # metres above the robot base


@dataclass
class ScannetOptions:
    mesh: str | None = None  # the labelled mesh (default: <scene>_vh_clean_2.labels.ply)
    render_semantic: bool = True  # render semantic images from the labelled mesh
    camera_height: float = CAMERA_HEIGHT  # metres above the floor of rendered views (--render)


@dataclass
class MeshOptions:
    label_names: str | None = None  # names file, one label name per line (line i = id i)
    label_property: str | None = None  # PLY property holding the label ids (None: found)
    y_up: bool = False  # the mesh is y up (glTF, most tools): rotate it to z up
    camera_height: float = CAMERA_HEIGHT  # metres above the floor of rendered views


#: ``--intrinsics fr1|fr2|fr3``: the colour cameras of the TUM RGB-D benchmark's sensors
#: (fx, fy, cx, cy as the benchmark publishes them)
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


@dataclass
class TumOptions:
    depth_scale: float = 5000.0  # depth png units per metre
    max_dt: float = 0.02  # seconds: colour / pose farther from a depth frame's time -> skipped


@dataclass
class ReplicaOptions:
    depth_scale: float = 6553.5  # depth png units per metre
