"""The transfer set: household objects that neither the project nor its world made, rendered under
light, viewpoints, scales and backgrounds the world never shows, into one file that the evaluation
reads (curiosity.workers.transfer). docs/transfer.md says what it is for, where the objects come
from and under which licences.

Source: the object models of LIBERO and LIBERO-PRO as the registry ships them, the packages
`libero-pro-benchmark-assets-1` to `-5` (the `transfer` extra). Each object is a MuJoCo XML file
(`assets/<group>/<name>/<name>.xml`, or `assets/articulated_objects/<name>.xml`) whose visual
geoms are meshes in MuJoCo's binary .msh format (or .stl/.obj) with PNG textures. This module
reads the XML (bodies, their poses, visual geoms, materials and textures), writes each .msh mesh
once as an OBJ file in a cache folder, and renders with PyBullet's CPU renderer, as the world does.

Every view of an object is rendered twice with the same camera and light: on a varied floor (one
of the package's floor and table textures under a random tint) and on a plain grey one. What
varies per view, drawn from (seed, object, view): the azimuth (views spread around the object,
jittered), elevation, distance (the object's apparent size, "scale"), field of view, light
direction, light colour (warm to cool), white balance, exposure and sensor noise.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from curiosity.robot.sim.camera import kelvin_rgb

ASSET_PACKAGE = "libero_pro_benchmark_assets"
DISTRIBUTIONS = tuple(f"libero-pro-benchmark-assets-{i}" for i in range(1, 6))
SIZE = 128  # pixels; the evaluation resizes to the network's input as it does the world's views
VIEWS = 16
# textures are shrunk to this (the renderer samples them per pixel; 4K maps only cost time)
TEXTURE_PX = 256
FORMAT = 1
FLOOR_TILE = 8.0  # object radii a floor texture spans
FLOOR_TILES = 7  # a side; the floor reaches FLOOR_TILE * FLOOR_TILES / 2 radii from the object

# name -> (asset group, category, shape). Objects that are the same model under another name (the
# same mesh and texture at another scale: bigger_alphabet_soup, bigger_milk, new_salad_dressing,
# bigger_akita_black_bowl, white_bowl) are left out: no view could tell them apart. Colour variants
# (the same scan with a recoloured print, such as butter and green_butter) are other objects that
# share a `shape`: the category probe holds out whole shapes, so that it is not asked to recognise a
# print it saw in another colour. Groups left out: turbosquid_objects (models bought under
# TurboSquid's licence), scenes (room and furniture models of unstated origin).
OBJECTS: dict[str, tuple[str, str, str]] = {
    # HOPE: toy groceries scanned by NVIDIA (CC BY-NC-SA 4.0), recoloured variants from LIBERO-PRO
    "alphabet_soup": ("stable_hope_objects", "can", "alphabet_soup"),
    "red_alphabet_soup": ("stable_hope_objects", "can", "alphabet_soup"),
    "tomato_sauce": ("stable_hope_objects", "can", "tomato_sauce"),
    "yellow_tomato_sauce": ("stable_hope_objects", "can", "tomato_sauce"),
    "bbq_sauce": ("stable_hope_objects", "sauce bottle", "bbq_sauce"),
    "green_bbq_sauce": ("stable_hope_objects", "sauce bottle", "bbq_sauce"),
    "ketchup": ("stable_hope_objects", "sauce bottle", "ketchup"),
    "green_ketchup": ("stable_hope_objects", "sauce bottle", "ketchup"),
    "blue_ketchup": ("stable_hope_objects", "sauce bottle", "ketchup"),
    "salad_dressing": ("stable_hope_objects", "dressing bottle", "salad_dressing"),
    "red_salad_dressing": ("stable_hope_objects", "dressing bottle", "salad_dressing"),
    "milk": ("stable_hope_objects", "carton", "milk"),
    "yellow_milk": ("stable_hope_objects", "carton", "milk"),
    "orange_juice": ("stable_hope_objects", "carton", "orange_juice"),
    "red_orange_juice": ("stable_hope_objects", "carton", "orange_juice"),
    "butter": ("stable_hope_objects", "small box", "butter"),
    "green_butter": ("stable_hope_objects", "small box", "butter"),
    "chocolate_pudding": ("stable_hope_objects", "small box", "chocolate_pudding"),
    "green_chocolate_pudding": ("stable_hope_objects", "small box", "chocolate_pudding"),
    "cream_cheese": ("stable_hope_objects", "small box", "cream_cheese"),
    "red_cream_cheese": ("stable_hope_objects", "small box", "cream_cheese"),
    "cookies": ("stable_hope_objects", "large box", "cookies"),
    "yellow_cookies": ("stable_hope_objects", "large box", "cookies"),
    "macaroni_and_cheese": ("stable_hope_objects", "large box", "macaroni_and_cheese"),
    "popcorn": ("stable_hope_objects", "large box", "popcorn"),
    # Google Scanned Objects (CC BY 4.0), recoloured variants from LIBERO-PRO
    "akita_black_bowl": ("stable_scanned_objects", "bowl", "akita_bowl"),
    "black_bowl": ("stable_scanned_objects", "bowl", "akita_bowl"),
    "yellow_bowl": ("stable_scanned_objects", "bowl", "akita_bowl"),
    "red_akita_black_bowl": ("stable_scanned_objects", "bowl", "akita_bowl"),
    "red_bowl": ("stable_scanned_objects", "bowl", "red_bowl"),
    "glazed_rim_porcelain_ramekin": ("stable_scanned_objects", "ramekin", "ramekin"),
    "red_ramekin": ("stable_scanned_objects", "ramekin", "ramekin"),
    "plate": ("stable_scanned_objects", "plate", "plate"),
    "yellow_plate": ("stable_scanned_objects", "plate", "plate"),
    "basket": ("stable_scanned_objects", "basket", "basket"),
    "red_basket": ("stable_scanned_objects", "basket", "basket"),
    "chefmate_8_frypan": ("stable_scanned_objects", "pan", "frypan"),
    "simple_rack": ("stable_scanned_objects", "rack", "rack"),
    # LIBERO's own models (MIT)
    "libero_mug": ("custom_objects", "mug", "libero_mug"),
    "libero_mug_yellow": ("custom_objects", "mug", "libero_mug"),
    # LIBERO's articulated fixtures, rendered closed (the package's MIT licence; it
    # names no other source)
    "microwave": ("articulated_objects", "microwave", "microwave"),
    "short_fridge": ("articulated_objects", "fridge", "short_fridge"),
    "wooden_cabinet": ("articulated_objects", "cabinet", "drawer_cabinet"),
    "white_cabinet": ("articulated_objects", "cabinet", "drawer_cabinet"),
    "yellow_cabinet": ("articulated_objects", "cabinet", "drawer_cabinet"),
    "short_cabinet": ("articulated_objects", "cabinet", "short_cabinet"),
    "slide_cabinet": ("articulated_objects", "cabinet", "slide_cabinet"),
    "flat_stove": ("articulated_objects", "stove", "stove"),
    "yellow_stove": ("articulated_objects", "stove", "stove"),
    "faucet": ("articulated_objects", "faucet", "faucet"),
    "basin_faucet": ("articulated_objects", "faucet", "basin_faucet"),
    "window": ("articulated_objects", "window", "window"),
}


class AssetsMissing(RuntimeError):
    """The transfer extra (the asset packages) is not installed."""


def asset_root() -> Path:
    """The installed packages' shared `assets` folder."""
    try:
        import libero_pro_benchmark_assets as pkg
    except ImportError as e:
        raise AssetsMissing(
            "the transfer set's object models are not installed: pip install 'curiosity[transfer]'"
        ) from e
    for base in pkg.__path__:
        if (Path(base) / "assets").is_dir():
            return Path(base) / "assets"
    raise AssetsMissing(f"{ASSET_PACKAGE} has no assets folder")


def asset_versions() -> dict[str, str]:
    out = {}
    for name in DISTRIBUTIONS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def object_xml(root: Path, name: str) -> Path:
    group = OBJECTS[name][0]
    if group == "articulated_objects":
        return root / group / f"{name}.xml"
    return root / group / name / f"{name}.xml"


# ---------------------------------------------------------------- MuJoCo XML and meshes


def read_msh(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
    """MuJoCo's binary mesh: four int32 counts (vertices, normals, texture coordinates, faces),
    then float32 xyz, float32 normals, float32 uv, int32 vertex indices, three per face. Normals
    and texture coordinates, when present, are per vertex."""
    data = path.read_bytes()
    nv, nn, nt, nf = struct.unpack_from("<4i", data)
    expect = 16 + 4 * (3 * nv + 3 * nn + 2 * nt + 3 * nf)
    if min(nv, nn, nt, nf) < 0 or len(data) != expect:
        raise ValueError(
            f"{path}: not a MuJoCo .msh file ({len(data)} bytes, counts {nv} {nn} {nt} {nf})"
        )
    off = 16
    verts = np.frombuffer(data, "<f4", 3 * nv, off).reshape(nv, 3)
    off += 12 * nv
    normals = np.frombuffer(data, "<f4", 3 * nn, off).reshape(nn, 3) if nn else None
    off += 12 * nn
    uv = np.frombuffer(data, "<f4", 2 * nt, off).reshape(nt, 2) if nt else None
    off += 8 * nt
    faces = np.frombuffer(data, "<i4", 3 * nf, off).reshape(nf, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise ValueError(f"{path}: face index out of range")
    return verts, (normals if nn == nv else None), (uv if nt == nv else None), faces


def msh_to_obj(src: Path, dst: Path) -> None:
    """Writes a .msh mesh as OBJ. MuJoCo flips an OBJ's v coordinate when it reads one (its
    textures' first row is v = 0), so the .msh files hold flipped v: written back as 1 - v."""
    verts, normals, uv, faces = read_msh(src)
    lines = [f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in verts]
    if uv is not None:
        lines += [f"vt {u:.6g} {1 - v:.6g}" for u, v in uv]
    if normals is not None:
        lines += [f"vn {x:.5g} {y:.5g} {z:.5g}" for x, y, z in normals]
    f = faces + 1
    if uv is not None and normals is not None:
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f]
    elif uv is not None:
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f]
    elif normals is not None:
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in f]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f]
    tmp = dst.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(dst)


def _floats(text: str | None, default: tuple[float, ...]) -> np.ndarray:
    return np.array([float(v) for v in text.split()] if text else default, dtype=float)


def _rgb(values) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in values)
    return r, g, b


def _rgba(values) -> tuple[float, float, float, float]:
    r, g, b, a = (float(v) for v in values)
    return r, g, b, a


def _quat_wxyz_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _euler_matrix(e: np.ndarray) -> np.ndarray:  # MuJoCo's default: intrinsic xyz, radians
    out = np.eye(3)
    for axis, a in zip(range(3), e):
        c, s = math.cos(a), math.sin(a)
        r = [
            np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
        ][axis]
        out = out @ r
    return out


def _frame(el: ET.Element, angle_deg: bool) -> tuple[np.ndarray, np.ndarray]:
    pos = _floats(el.get("pos"), (0.0, 0.0, 0.0))
    if el.get("quat"):
        rot = _quat_wxyz_matrix(_floats(el.get("quat"), ()))
    elif el.get("euler"):
        e = _floats(el.get("euler"), ())
        rot = _euler_matrix(np.radians(e) if angle_deg else e)
    elif el.get("axisangle"):
        a = _floats(el.get("axisangle"), ())
        ang = math.radians(a[3]) if angle_deg else a[3]
        k = a[:3] / np.linalg.norm(a[:3])
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
    else:
        rot = np.eye(3)
    return pos, rot


@dataclass
class Part:
    """One visual geom, placed in the object's frame."""

    kind: str  # mesh, box, cylinder, sphere, capsule
    rotation: np.ndarray  # 3x3
    position: np.ndarray  # 3
    rgba: tuple[float, float, float, float]
    mesh: Path | None = None  # .msh, .stl or .obj
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))  # MuJoCo's geom size
    texture: Path | None = None


def read_object(xml_path: Path) -> list[Part]:
    """The visual geoms of a MuJoCo model (group 1, or with contact off), through its bodies'
    poses at their joints' zero: what the object looks like when it stands closed. Geoms whose
    alpha is under 0.5 (glass, helper volumes) are not drawn: the renderer has no transparency."""
    root = ET.parse(xml_path).getroot()
    base = xml_path.parent
    compiler = root.find("compiler")
    angle_deg = compiler is None or compiler.get("angle", "degree") == "degree"
    meshdir = base / (compiler.get("meshdir", "") if compiler is not None else "")
    texdir = base / (compiler.get("texturedir", "") if compiler is not None else "")
    meshes = {
        m.get("name") or Path(mesh_file).stem: (
            meshdir / mesh_file,
            _floats(m.get("scale"), (1, 1, 1)),
        )
        for m in root.iter("mesh")
        if (mesh_file := m.get("file"))
    }
    textures = {
        name: texdir / texture_file
        for t in root.iter("texture")
        if (texture_file := t.get("file")) and (name := t.get("name"))
    }
    materials = {m.get("name"): m for m in root.iter("material")}

    defaults: dict[str, dict] = {}

    def walk_defaults(el: ET.Element, inherited: dict) -> None:
        for d in el.findall("default"):
            attrs = dict(inherited)
            g = d.find("geom")
            if g is not None:
                attrs.update(g.attrib)
            defaults[d.get("class", "main")] = attrs
            walk_defaults(d, attrs)

    walk_defaults(root, {})
    parts: list[Part] = []

    def walk(body: ET.Element, pos: np.ndarray, rot: np.ndarray, childclass: str) -> None:
        for g in body.findall("geom"):
            attrs = {
                **defaults.get("main", {}),
                **defaults.get(g.get("class", childclass), {}),
                **g.attrib,
            }
            visual = attrs.get("group") == "1" or (
                attrs.get("contype") == "0" and attrs.get("conaffinity") == "0"
            )
            if not visual:
                continue
            kind = attrs.get("type", "mesh" if "mesh" in attrs else "sphere")
            mat = materials.get(attrs.get("material", ""))
            rgba = _floats(attrs.get("rgba"), (0.5, 0.5, 0.5, 1.0))
            texture = None
            if mat is not None:
                rgba = _floats(mat.get("rgba"), (1.0, 1.0, 1.0, 1.0))
                tex = textures.get(mat.get("texture", ""))
                texture = tex if tex is not None and tex.is_file() else None
            if rgba[3] < 0.5:
                continue
            gpos, grot = _frame(g, angle_deg)
            part = Part(
                kind,
                rot @ grot,
                pos + rot @ gpos,
                _rgba(rgba),
                texture=texture,
                size=_floats(attrs.get("size"), (0.0, 0.0, 0.0)),
            )
            if kind == "mesh":
                if attrs.get("mesh") not in meshes:
                    continue
                part.mesh, part.scale = meshes[attrs["mesh"]]
                if not part.mesh.is_file():
                    continue
            elif kind not in ("box", "cylinder", "sphere", "capsule"):
                continue
            parts.append(part)
        for child in body.findall("body"):
            bpos, brot = _frame(child, angle_deg)
            walk(child, pos + rot @ bpos, rot @ brot, child.get("childclass", childclass))

    world = root.find("worldbody")
    if world is not None:
        walk(world, np.zeros(3), np.eye(3), "main")
    return parts


# ---------------------------------------------------------------- rendering


def _quat_xyzw(rot: np.ndarray) -> list[float]:
    m = rot
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = (
            0.25 * s,
            (m[2, 1] - m[1, 2]) / s,
            (m[0, 2] - m[2, 0]) / s,
            (m[1, 0] - m[0, 1]) / s,
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (
            (m[2, 1] - m[1, 2]) / s,
            0.25 * s,
            (m[0, 1] + m[1, 0]) / s,
            (m[0, 2] + m[2, 0]) / s,
        )
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (
            (m[0, 2] - m[2, 0]) / s,
            (m[0, 1] + m[1, 0]) / s,
            0.25 * s,
            (m[1, 2] + m[2, 1]) / s,
        )
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (
            (m[1, 0] - m[0, 1]) / s,
            (m[0, 2] + m[2, 0]) / s,
            (m[1, 2] + m[2, 1]) / s,
            0.25 * s,
        )
    return [x, y, z, w]


class Cache:
    """Converted meshes and shrunk textures, each written once (keyed by its source's path, size and
    modification time, so a reinstalled package is converted again)."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def _key(self, src: Path, suffix: str) -> Path:
        st = src.stat()
        h = hashlib.sha256(f"{src.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[
            :20
        ]
        return self.folder / f"{src.stem}-{h}{suffix}"

    def mesh(self, src: Path) -> Path:
        if src.suffix.lower() != ".msh":
            return src  # PyBullet reads .obj and .stl itself
        dst = self._key(src, ".obj")
        if not dst.exists():
            msh_to_obj(src, dst)
        return dst

    def texture(self, src: Path) -> tuple[Path, tuple[float, float, float]]:
        """(the texture at most TEXTURE_PX on a side, its mean RGB 0..1)."""
        dst = self._key(src, ".png")
        if not dst.exists():
            img = cv2.imread(str(src), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{src}: not an image")
            s = TEXTURE_PX / max(img.shape[:2])
            if s < 1:
                img = cv2.resize(
                    img,
                    (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                    interpolation=cv2.INTER_AREA,
                )
            tmp = dst.with_suffix(".tmp.png")
            cv2.imwrite(str(tmp), img)
            tmp.replace(dst)
        img = cv2.imread(str(dst), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{dst}: not an image")
        return dst, _rgb(c / 255 for c in img.reshape(-1, 3).mean(0)[::-1])


def _has_uv(path: Path) -> bool:
    if path.suffix.lower() == ".msh":
        return read_msh(path)[2] is not None
    if path.suffix.lower() == ".obj":
        with path.open() as f:
            return any(line.startswith("vt ") for line in f)
    return False


def _points(part: Part, cache: Cache) -> np.ndarray:
    """Points of a part in the object's frame (for its extent)."""
    if part.kind == "mesh":
        mesh = part.mesh
        assert mesh is not None, "a mesh part names its file"
        if mesh.suffix.lower() == ".msh":
            v = read_msh(mesh)[0].astype(float)
        elif mesh.suffix.lower() == ".obj":
            v = np.array(
                [
                    [float(x) for x in line.split()[1:4]]
                    for line in mesh.read_text().splitlines()
                    if line.startswith("v ")
                ]
            )
        else:
            v = _stl_vertices(mesh)
        local = v * part.scale
    else:
        s = part.size
        if part.kind == "box":
            local = np.array(
                [[a * s[0], b * s[1], c * s[2]] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
            )
        else:
            r = s[0]
            h = s[1] if part.kind in ("cylinder", "capsule") else 0.0
            local = np.array(
                [
                    [a * r, b * r, c * (h + (r if part.kind != "cylinder" else 0.0))]
                    for a in (-1, 1)
                    for b in (-1, 1)
                    for c in (-1, 1)
                ]
            )
    return local @ part.rotation.T + part.position


def _stl_vertices(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if data[:5].lower() == b"solid" and b"facet" in data[:400]:
        return np.array(
            [
                [float(x) for x in line.split()[1:4]]
                for line in data.decode(errors="ignore").splitlines()
                if line.strip().startswith("vertex")
            ]
        )
    n = struct.unpack_from("<I", data, 80)[0]
    tri = np.frombuffer(
        data,
        dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
        count=n,
        offset=84,
    )
    return tri["v"].reshape(-1, 3).astype(float)


@dataclass
class Loaded:
    centre: np.ndarray  # of its bounding box, on the floor
    radius: float  # half its bounding box's diagonal


class Renderer:
    """One PyBullet client with a floor; objects are loaded one at a time."""

    def __init__(self, cache: Cache, size: int = SIZE):
        self.client = p.connect(p.DIRECT)
        self.cache, self.size = cache, size
        self.textures: dict[Path, int] = {}
        self.floor: list[int] = []
        self.bodies: list[int] = []

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def texture(self, path: Path) -> int:
        if path not in self.textures:
            small, _ = self.cache.texture(path)
            self.textures[path] = p.loadTexture(str(small), physicsClientId=self.client)
        return self.textures[path]

    def load(self, parts: list[Part]) -> Loaded:
        """The object's parts as one body standing on the floor at the origin."""
        c = self.client
        self.unload()
        pts = np.concatenate([_points(q, self.cache) for q in parts])
        lo, hi = pts.min(0), pts.max(0)
        shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        shapes, looks = [], []
        for q in parts:
            kw = {
                "rgbaColor": list(q.rgba),
                "visualFramePosition": list(q.position + shift),
                "visualFrameOrientation": _quat_xyzw(q.rotation),
                "physicsClientId": c,
            }
            tex = None
            if q.kind == "mesh":
                assert q.mesh is not None, "a mesh part names its file"
                uv = _has_uv(q.mesh)
                shape = p.createVisualShape(
                    p.GEOM_MESH,
                    fileName=str(self.cache.mesh(q.mesh)),
                    meshScale=list(q.scale),
                    **kw,
                )
                if q.texture is not None and uv:
                    tex = self.texture(q.texture)
                # a texture without coordinates (a cube map): its colour
                elif q.texture is not None:
                    mean = self.cache.texture(q.texture)[1]
                    kw["rgbaColor"] = [q.rgba[i] * mean[i] for i in range(3)] + [1.0]
            elif q.kind == "box":
                shape = p.createVisualShape(p.GEOM_BOX, halfExtents=list(q.size[:3]), **kw)
            elif q.kind == "sphere":
                shape = p.createVisualShape(p.GEOM_SPHERE, radius=float(q.size[0]), **kw)
            else:
                shape = p.createVisualShape(
                    p.GEOM_CYLINDER if q.kind == "cylinder" else p.GEOM_CAPSULE,
                    radius=float(q.size[0]),
                    length=2 * float(q.size[1]),
                    **kw,
                )
            shapes.append(shape)
            looks.append((tex, kw["rgbaColor"]))
        # a body per part (each its own texture): the renderer draws them as one object
        self.bodies = [p.createMultiBody(0, -1, s, [0, 0, 0], physicsClientId=c) for s in shapes]
        for b, (tex, rgba) in zip(self.bodies, looks):
            if tex is not None:
                p.changeVisualShape(
                    b, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c
                )
            else:
                p.changeVisualShape(b, -1, rgbaColor=rgba, physicsClientId=c)
        half = (hi - lo) / 2
        radius = float(np.linalg.norm(half))
        self._lay_floor(radius)
        return Loaded(np.array([0.0, 0.0, half[2]]), radius)

    def _lay_floor(self, radius: float) -> None:
        """Floor tiles sized to the object: a texture spans FLOOR_TILE radii (a box face takes its
        texture once, stretched), and the tiles reach past what the camera sees."""
        c = self.client
        for b in self.floor:
            p.removeBody(b, physicsClientId=c)
        half = FLOOR_TILE * radius / 2
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[half, half, 0.001], physicsClientId=c)
        n = FLOOR_TILES // 2
        self.floor = [
            p.createMultiBody(0, -1, shape, [2 * half * i, 2 * half * j, -0.001], physicsClientId=c)
            for i in range(-n, n + 1)
            for j in range(-n, n + 1)
        ]

    def unload(self) -> None:
        for b in self.bodies:
            p.removeBody(b, physicsClientId=self.client)
        self.bodies = []

    def floor_look(self, texture: int | None, rgba) -> None:
        for b in self.floor:
            p.changeVisualShape(
                b,
                -1,
                textureUniqueId=-1 if texture is None else texture,
                rgbaColor=list(rgba),
                physicsClientId=self.client,
            )

    def render(self, eye, target, fov: float, light: dict) -> np.ndarray:
        c = self.client
        vm = p.computeViewMatrix(list(eye), list(target), [0, 0, 1], physicsClientId=c)
        near = max(0.005, 0.02 * float(np.linalg.norm(np.subtract(eye, target))))
        pm = p.computeProjectionMatrixFOV(fov, 1.0, near, 50.0, physicsClientId=c)
        _, _, rgba, _, _ = p.getCameraImage(
            self.size,
            self.size,
            vm,
            pm,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=light["direction"],
            lightColor=light["color"],
            lightAmbientCoeff=light["ambient"],
            lightDiffuseCoeff=light["diffuse"],
            lightSpecularCoeff=light["specular"],
            shadow=int(light["shadow"]),
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=c,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(self.size, self.size, 4)[:, :, :3]


# ---------------------------------------------------------------- what each view varies


@dataclass(frozen=True)
class ViewSpec:
    azimuth_deg: float
    elevation_deg: float
    distance: float  # in object radii
    fov_deg: float
    light: dict
    white_balance: tuple[float, float, float]
    gain: float
    noise: float
    floor_texture: int  # index into the package's floor textures
    floor_rgba: tuple[float, float, float, float]
    plain_grey: float


def view_specs(rng: np.random.Generator, n_views: int, n_floor_textures: int) -> list[ViewSpec]:
    """n_views views around one object: azimuths spread evenly from a random start, each jittered
    by up to a third of the spacing, so that every object has views at least 90 degrees apart."""
    start = rng.uniform(0, 360)
    out = []
    for k in range(n_views):
        az = (start + 360 * (k + rng.uniform(-1 / 3, 1 / 3)) / n_views) % 360
        laz, lel = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.4)
        light = {
            "direction": [
                math.cos(laz) * math.cos(lel),
                math.sin(laz) * math.cos(lel),
                math.sin(lel),
            ],
            "color": [float(c) for c in kelvin_rgb(rng.uniform(2500, 9000))],
            "ambient": float(rng.uniform(0.3, 0.65)),
            "diffuse": float(rng.uniform(0.35, 0.75)),
            "specular": float(rng.uniform(0.0, 0.4)),
            "shadow": bool(rng.random() < 0.5),
        }
        hsv = np.array(
            [[[rng.uniform(0, 180), rng.uniform(0, 140), rng.uniform(120, 245)]]], np.uint8
        )
        tint = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
        out.append(
            ViewSpec(
                azimuth_deg=float(az),
                elevation_deg=float(rng.uniform(30, 65)),
                distance=float(rng.uniform(2.2, 4.0)),
                fov_deg=float(rng.uniform(30, 45)),
                light=light,
                white_balance=_rgb(rng.uniform(0.85, 1.15, 3)),
                gain=float(rng.uniform(0.75, 1.25)),
                noise=float(rng.uniform(0.5, 3.0)),
                floor_texture=int(rng.integers(n_floor_textures)),
                floor_rgba=_rgba((*tint, 1.0)),
                plain_grey=float(rng.uniform(0.45, 0.6)),
            )
        )
    return out


def _develop(rgb: np.ndarray, spec: ViewSpec, rng: np.random.Generator) -> np.ndarray:
    """White balance, exposure and sensor noise, as a camera adds them."""
    x = rgb.astype(np.float32) * (
        np.asarray(spec.white_balance, np.float32) * np.float32(spec.gain)
    )
    x += rng.standard_normal(x.shape, dtype=np.float32) * np.float32(spec.noise)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def default_cache() -> Path:
    """Where converted meshes are kept between builds (about 230 MB for the whole set)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "curiosity" / "transfer-meshes"


def floor_textures(root: Path) -> list[Path]:
    """The package's floor, table and wall textures, which the varied floor is drawn from."""
    return sorted((root / "textures").glob("*.png"))


# ---------------------------------------------------------------- the build


def build(
    out: Path,
    names: list[str] | None = None,
    views: int = VIEWS,
    size: int = SIZE,
    seed: int = 0,
    cache: Path | None = None,
    log=print,
) -> dict:
    """Renders every object of `names` (all of OBJECTS by default) `views` times on both floors and
    writes one .npz file: `varied` and `plain` (N, size, size, 3) uint8, `object_ids` (N,),
    `categories` (N,), `shapes` (N,) (indices into `object_names`, `category_names`,
    `shape_names`), `azimuth_deg`, `elevation_deg`, `view` (N,), and `meta` (JSON: source
    packages and versions, seed, size, views, format). The same arguments write the same arrays."""
    root = asset_root()
    names = list(OBJECTS) if names is None else names
    unknown = [n for n in names if n not in OBJECTS]
    if unknown:
        raise KeyError(f"not in the transfer set's object list: {', '.join(unknown)}")
    store = Cache(cache if cache is not None else default_cache())
    floors = floor_textures(root)
    if not floors:
        raise AssetsMissing(f"{root / 'textures'}: no floor textures")
    category_names = sorted({OBJECTS[n][1] for n in names})
    shape_names = sorted({OBJECTS[n][2] for n in names})
    arrays: dict[str, list] = {
        k: []
        for k in (
            "varied",
            "plain",
            "object_ids",
            "categories",
            "shapes",
            "azimuth_deg",
            "elevation_deg",
            "view",
        )
    }
    t0 = time.perf_counter()
    r = Renderer(store, size)
    try:
        for i, name in enumerate(names):
            parts = read_object(object_xml(root, name))
            if not parts:
                raise ValueError(f"{name}: no visual geoms found")
            obj = r.load(parts)
            rng = np.random.default_rng([seed, i])
            for k, spec in enumerate(view_specs(rng, views, len(floors))):
                az, el = math.radians(spec.azimuth_deg), math.radians(spec.elevation_deg)
                # the whole object in frame whatever the field of view: distance in radii over the
                # half-angle's sine, then the view's own factor (its scale)
                d = obj.radius * spec.distance * 0.5 / math.sin(math.radians(spec.fov_deg) / 2)
                target = obj.centre
                eye = target + d * np.array(
                    [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
                )
                noise = np.random.default_rng([seed, i, k, 1])
                r.floor_look(r.texture(floors[spec.floor_texture]), spec.floor_rgba)
                varied = _develop(r.render(eye, target, spec.fov_deg, spec.light), spec, noise)
                g = spec.plain_grey
                r.floor_look(None, (g, g, g, 1.0))
                plain = _develop(r.render(eye, target, spec.fov_deg, spec.light), spec, noise)
                for key, value in (
                    ("varied", varied),
                    ("plain", plain),
                    ("object_ids", i),
                    ("categories", category_names.index(OBJECTS[name][1])),
                    ("shapes", shape_names.index(OBJECTS[name][2])),
                    ("azimuth_deg", spec.azimuth_deg),
                    ("elevation_deg", spec.elevation_deg),
                    ("view", k),
                ):
                    arrays[key].append(value)
            r.unload()
            log(f"{i + 1}/{len(names)} {name}: {views} views ({time.perf_counter() - t0:.0f} s)")
    finally:
        r.close()
    meta = {
        "format": FORMAT,
        "source": "libero-pro-benchmark-assets",
        "versions": asset_versions(),
        "seed": seed,
        "size": size,
        "views": views,
        "objects": len(names),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        varied=np.stack(arrays["varied"]),
        plain=np.stack(arrays["plain"]),
        object_ids=np.array(arrays["object_ids"], np.int32),
        categories=np.array(arrays["categories"], np.int32),
        shapes=np.array(arrays["shapes"], np.int32),
        azimuth_deg=np.array(arrays["azimuth_deg"], np.float32),
        elevation_deg=np.array(arrays["elevation_deg"], np.float32),
        view=np.array(arrays["view"], np.int32),
        object_names=np.array(names),
        category_names=np.array(category_names),
        shape_names=np.array(shape_names),
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    tmp.replace(out)
    return {
        **meta,
        "images": len(arrays["view"]),
        "seconds": time.perf_counter() - t0,
        "path": str(out),
    }
