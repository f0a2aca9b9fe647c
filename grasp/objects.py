"""Graspable objects as every part of the project sees them: mesh, collision hulls, mass
properties and stable poses, all in the object's own frame F_obj.

Bundled assets live in `assets/objects/<name>/` as `object.json` (properties and stable
poses), `mesh.stl` (the watertight mesh, F_obj) and `hulls.npz` (convex collision pieces,
arrays `hull_0`, `hull_1`, ... of vertices). `assets/build.py` writes them.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp.plane import normalize_plane

FloatArray = NDArray[np.float64]

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
OBJECTS_DIR = ASSETS_DIR / "objects"
PRIMITIVES_DIR = ASSETS_DIR / "primitives"
TRIALS_DIR = ASSETS_DIR / "trials"
"""Labelled trials of the bundled objects (`training.outcomes`): `NAME.csv` (primitives,
decoded samples and near-misses) and `NAME_served_SEED.csv` (grasps the service returned)."""

STABLE_POSE_MIN_PROBABILITY = 0.05
"""Stable poses less likely than this are dropped unless an asset names them (design.md 3)."""


class UnknownObjectError(LookupError):
    """No bundled asset (or stored object) of that name."""


class UnknownStablePoseError(LookupError):
    """The object has no stable pose of that index."""


@dataclass(frozen=True)
class StablePose:
    """A resting pose: `world_from_obj` puts the object on the table top (world z = 0)."""

    index: int
    probability: float
    plane: tuple[float, float, float, float]
    world_from_obj: tuple[tuple[float, ...], ...]

    def transform(self) -> FloatArray:
        return np.asarray(self.world_from_obj, dtype=np.float64)

    def plane_array(self) -> FloatArray:
        return np.asarray(self.plane, dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "probability": self.probability,
            "plane": list(self.plane),
            "world_from_obj": [list(r) for r in self.world_from_obj],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> StablePose:
        plane = normalize_plane(data["plane"])
        t = np.asarray(data["world_from_obj"], dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError("world_from_obj must be 4x4")
        return cls(
            index=int(data["index"]),
            probability=float(data["probability"]),
            plane=(float(plane[0]), float(plane[1]), float(plane[2]), float(plane[3])),
            world_from_obj=tuple(tuple(float(v) for v in row) for row in t),
        )


@dataclass(frozen=True)
class ObjectModel:
    """Everything a trial, a sampler or a viewer needs to know about one object."""

    name: str
    vertices: FloatArray = field(repr=False)
    faces: NDArray[np.int64] = field(repr=False)
    hulls: tuple[FloatArray, ...] = field(repr=False)
    stable_poses: tuple[StablePose, ...]
    mass_kg: float
    density_kg_m3: float
    friction: float
    center_of_mass: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]
    """Inertia tensor about the centre of mass, axes of F_obj (kg m^2)."""
    material: str = "unspecified"
    properties: dict[str, Any] = field(default_factory=dict)
    """Free-form facts with their sources (material, friction and density references)."""

    def stable_pose(self, index: int) -> StablePose:
        for pose in self.stable_poses:
            if pose.index == index:
                return pose
        known = ", ".join(str(p.index) for p in self.stable_poses)
        raise UnknownStablePoseError(
            f"object {self.name!r} has no stable pose {index} (it has {known})"
        )

    @property
    def extents_m(self) -> FloatArray:
        return np.ptp(self.vertices, axis=0)

    def hulls_to_bytes(self) -> bytes:
        return hulls_to_bytes(self.hulls)

    def mesh_to_stl_bytes(self) -> bytes:
        """Binary STL of the watertight mesh (what the database and the viewer keep)."""
        import trimesh  # local: trimesh is a heavy import and only some callers need it

        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        data = mesh.export(file_type="stl")
        if not isinstance(data, bytes):
            raise TypeError("trimesh returned a non-binary STL export")
        return data

    @property
    def sha256(self) -> str:
        """Content hash of geometry and physical properties: a cache key for compiled scenes."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.faces, dtype=np.int64).tobytes())
        h.update(self.hulls_to_bytes())
        h.update(json.dumps(self.metadata_json(), sort_keys=True).encode())
        return h.hexdigest()

    def metadata_json(self) -> dict[str, Any]:
        """The JSON of `object.json` (everything but the mesh and hull arrays)."""
        return {
            "name": self.name,
            "material": self.material,
            "mass_kg": self.mass_kg,
            "density_kg_m3": self.density_kg_m3,
            "friction": self.friction,
            "center_of_mass": list(self.center_of_mass),
            "inertia": [list(r) for r in self.inertia],
            "stable_poses": [p.to_json() for p in self.stable_poses],
            "properties": self.properties,
        }


def same_object(a: ObjectModel, b: ObjectModel, atol_m: float = 1e-6) -> bool:
    """Whether `a` and `b` are the same object: the same metadata (name, physical properties,
    stable poses), collision hulls and triangles, corners within `atol_m` (a stored mesh is
    float32 STL with unshared corners, so `sha256` differs after the round trip)."""
    if a.metadata_json() != b.metadata_json() or a.hulls_to_bytes() != b.hulls_to_bytes():
        return False
    ta, tb = a.vertices[a.faces], b.vertices[b.faces]
    return ta.shape == tb.shape and bool(np.allclose(ta, tb, rtol=0.0, atol=atol_m))


def hulls_to_bytes(hulls: tuple[FloatArray, ...] | list[FloatArray]) -> bytes:
    buf = io.BytesIO()
    arrays = {f"hull_{i}": np.asarray(h, np.float64) for i, h in enumerate(hulls)}
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def hulls_from_bytes(data: bytes) -> tuple[FloatArray, ...]:
    with np.load(io.BytesIO(data)) as npz:
        keys = sorted(npz.files, key=lambda k: int(k.split("_")[1]))
        return tuple(np.asarray(npz[k], dtype=np.float64) for k in keys)


def object_from_parts(
    metadata: dict[str, Any], vertices: FloatArray, faces: NDArray[np.int64], hulls_bytes: bytes
) -> ObjectModel:
    """Rebuild an `ObjectModel` from `metadata_json()`, mesh arrays and `hulls_to_bytes()`."""
    com = [float(v) for v in metadata["center_of_mass"]]
    inertia = [[float(v) for v in row] for row in metadata["inertia"]]
    return ObjectModel(
        name=str(metadata["name"]),
        vertices=np.asarray(vertices, dtype=np.float64),
        faces=np.asarray(faces, dtype=np.int64),
        hulls=hulls_from_bytes(hulls_bytes),
        stable_poses=tuple(StablePose.from_json(p) for p in metadata["stable_poses"]),
        mass_kg=float(metadata["mass_kg"]),
        density_kg_m3=float(metadata["density_kg_m3"]),
        friction=float(metadata["friction"]),
        center_of_mass=(com[0], com[1], com[2]),
        inertia=tuple((r[0], r[1], r[2]) for r in inertia),
        material=str(metadata.get("material", "unspecified")),
        properties=dict(metadata.get("properties", {})),
    )


def write_asset(obj: ObjectModel, root: Path = OBJECTS_DIR) -> Path:
    """Write `obj` as `root/<name>/{object.json, mesh.stl, hulls.npz}`; `load_asset` reads it."""
    folder = root / obj.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "mesh.stl").write_bytes(obj.mesh_to_stl_bytes())
    (folder / "hulls.npz").write_bytes(obj.hulls_to_bytes())
    (folder / "object.json").write_text(json.dumps(obj.metadata_json(), indent=2) + "\n")
    return folder


def asset_names(root: Path = OBJECTS_DIR) -> list[str]:
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "object.json").is_file())


def load_asset(name: str, root: Path = OBJECTS_DIR) -> ObjectModel:
    """Load a bundled object by name; `UnknownObjectError` names the known ones.

    Only the names `asset_names` lists are bundled objects: a path (`/tmp/x`, `../x`) never
    reaches the file system, whatever it points to."""
    known = asset_names(root)
    if name not in known:
        listed = ", ".join(known) or "none"
        raise UnknownObjectError(f"unknown object {name!r} (bundled objects: {listed})")
    folder = root / name
    import trimesh  # local: heavy import

    metadata = json.loads((folder / "object.json").read_text())
    mesh = trimesh.load_mesh(folder / "mesh.stl", process=False)
    mesh.merge_vertices()  # STL stores each triangle's corners; share them to be watertight
    return object_from_parts(
        metadata,
        np.asarray(mesh.vertices),
        np.asarray(mesh.faces),
        (folder / "hulls.npz").read_bytes(),
    )
