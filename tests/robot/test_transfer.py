"""The transfer set's builder: MuJoCo meshes and models read as they are, and a build that is a
function of its seed, on objects from the installed packages (the `transfer` extra)."""

import json
import struct

import numpy as np
import pytest
from typer.testing import CliRunner

from curiosity.robot.sim import transfer


def write_msh(path, verts, faces, uv=None, normals=None):
    nv, nn, nt, nf = (
        len(verts),
        0 if normals is None else len(normals),
        0 if uv is None else len(uv),
        len(faces),
    )
    blob = struct.pack("<4i", nv, nn, nt, nf) + np.asarray(verts, "<f4").tobytes()
    blob += b"" if normals is None else np.asarray(normals, "<f4").tobytes()
    blob += b"" if uv is None else np.asarray(uv, "<f4").tobytes()
    path.write_bytes(blob + np.asarray(faces, "<i4").tobytes())


SQUARE = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]


def test_a_msh_mesh_reads_back_and_becomes_an_obj_with_mujocos_v_flipped_back(tmp_path):
    uv = [[0, 0], [1, 0], [1, 0.25], [0, 0.25]]
    write_msh(tmp_path / "m.msh", SQUARE, [[0, 1, 2], [0, 2, 3]], uv=uv)
    verts, normals, coords, faces = transfer.read_msh(tmp_path / "m.msh")
    assert verts.tolist() == SQUARE and faces.tolist() == [[0, 1, 2], [0, 2, 3]] and normals is None
    assert coords.tolist() == uv
    transfer.msh_to_obj(tmp_path / "m.msh", tmp_path / "m.obj")
    lines = (tmp_path / "m.obj").read_text().splitlines()
    assert [line for line in lines if line.startswith("vt")] == [
        "vt 0 1",
        "vt 1 1",
        "vt 1 0.75",
        "vt 0 0.75",
    ]
    assert [line for line in lines if line.startswith("f")] == ["f 1/1 2/2 3/3", "f 1/1 3/3 4/4"]


def test_a_file_that_is_not_a_msh_mesh_is_refused(tmp_path):
    write_msh(tmp_path / "m.msh", SQUARE, [[0, 1, 2]])
    (tmp_path / "cut.msh").write_bytes((tmp_path / "m.msh").read_bytes()[:-4])
    with pytest.raises(ValueError, match="not a MuJoCo .msh"):
        transfer.read_msh(tmp_path / "cut.msh")
    write_msh(tmp_path / "bad.msh", SQUARE, [[0, 1, 7]])
    with pytest.raises(ValueError, match="out of range"):
        transfer.read_msh(tmp_path / "bad.msh")


MODEL = """<mujoco model="thing">
  <compiler angle="radian"/>
  <asset>
    <texture file="tex.png" name="t" type="2d"/>
    <material name="printed" texture="t"/>
    <material name="glass" rgba="1 1 1 0.2"/>
    <mesh file="visual/body.msh" name="body" scale="2 2 2"/>
  </asset>
  <default><default class="knob"><geom type="box" group="1" rgba="0 0 1 1" size="0.1 0.1 0.1"/>\
</default></default>
  <worldbody>
    <body pos="0 0 1">
      <geom type="mesh" mesh="body" group="1" material="printed"/>
      <geom type="box" size="1 1 1" group="0" rgba="0.8 0.8 0.8 0.3"/>
      <geom type="box" size="1 1 1" group="1" material="glass"/>
      <body name="door" pos="1 0 0" quat="0.70710678 0 0 0.70710678">
        <geom class="knob" pos="1 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_a_model_is_its_visual_geoms_placed_through_its_bodies(tmp_path):
    (tmp_path / "visual").mkdir()
    write_msh(tmp_path / "visual" / "body.msh", SQUARE, [[0, 1, 2]])
    (tmp_path / "tex.png").write_bytes(b"")
    (tmp_path / "thing.xml").write_text(MODEL)
    parts = transfer.read_object(tmp_path / "thing.xml")
    # the collision box (group 0) and the glass (alpha 0.2) are not drawn
    assert [q.kind for q in parts] == ["mesh", "box"]
    mesh, knob = parts
    assert mesh.mesh == tmp_path / "visual" / "body.msh" and mesh.scale.tolist() == [2, 2, 2]
    assert mesh.texture == tmp_path / "tex.png" and mesh.position.tolist() == [0, 0, 1]
    # the knob: its class's size and colour, 1 along the door's x, which is
    # turned 90 degrees about z
    assert knob.rgba == (0, 0, 1, 1) and knob.size.tolist() == [0.1, 0.1, 0.1]
    np.testing.assert_allclose(knob.position, [1, 1, 1], atol=1e-6)


def test_every_object_of_the_list_has_a_category_and_a_shape_and_the_probe_has_categories_to_ask():
    cats = {c for _, c, _ in transfer.OBJECTS.values()}
    assert len(transfer.OBJECTS) >= 50 and 15 <= len(cats) <= 22
    assert all(g != "turbosquid_objects" for g, _, _ in transfer.OBJECTS.values())
    shapes_per_cat = {c: {s for _, c2, s in transfer.OBJECTS.values() if c2 == c} for c in cats}
    assert sum(len(s) >= 2 for s in shapes_per_cat.values()) >= 6


@pytest.fixture(scope="module")
def assets():
    try:
        return transfer.asset_root()
    except transfer.AssetsMissing as e:
        pytest.skip(f"the transfer extra is not installed ({e})")


NAMES = ["butter", "green_butter", "red_ramekin"]


def test_a_build_is_a_function_of_its_seed(assets, tmp_path):
    cache = tmp_path / "cache"
    info = transfer.build(
        tmp_path / "a.npz", NAMES, views=2, size=64, seed=3, cache=cache, log=lambda _: None
    )
    assert info["images"] == 6 and info["objects"] == 3
    transfer.build(
        tmp_path / "b.npz", NAMES, views=2, size=64, seed=3, cache=cache, log=lambda _: None
    )
    transfer.build(
        tmp_path / "c.npz", NAMES, views=2, size=64, seed=4, cache=cache, log=lambda _: None
    )
    a, b, c = (np.load(tmp_path / f"{k}.npz") for k in "abc")
    assert (
        a["varied"].shape == (6, 64, 64, 3)
        and a["varied"].dtype == np.uint8
        and a["plain"].shape == (6, 64, 64, 3)
    )
    assert a["object_ids"].tolist() == [0, 0, 1, 1, 2, 2] and a["view"].tolist() == [0, 1] * 3
    assert [str(n) for n in a["object_names"]] == NAMES
    cats = [str(x) for x in a["category_names"]]
    assert [cats[i] for i in a["categories"]] == ["small box"] * 4 + ["ramekin"] * 2
    assert (
        a["shapes"][0] == a["shapes"][2] != a["shapes"][4]
    )  # butter and its green variant: one shape
    for key in ("varied", "plain", "azimuth_deg", "elevation_deg"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["varied"], c["varied"]) and not np.array_equal(
        a["azimuth_deg"], c["azimuth_deg"]
    )
    # two views of an object: spread around it, at least 60 degrees apart whatever the jitter
    gap = abs(float(a["azimuth_deg"][0]) - float(a["azimuth_deg"][1])) % 360
    assert min(gap, 360 - gap) >= 60
    meta = json.loads(str(a["meta"]))
    assert (
        meta["seed"] == 3
        and meta["views"] == 2
        and set(meta["versions"]) == set(transfer.DISTRIBUTIONS)
    )


def test_the_plain_floor_is_the_same_view_on_another_floor(assets, tmp_path):
    transfer.build(
        tmp_path / "s.npz",
        ["butter"],
        views=2,
        size=64,
        seed=0,
        cache=tmp_path / "cache",
        log=lambda _: None,
    )
    d = np.load(tmp_path / "s.npz")
    varied, plain = d["varied"].astype(int), d["plain"].astype(int)
    centre = (
        slice(28, 36),
        slice(28, 36),
    )  # the object, which is the same under the same light and camera
    assert np.abs(varied[:, centre[0], centre[1]] - plain[:, centre[0], centre[1]]).mean() < 2
    assert (
        np.abs(varied[:, :6, :6] - plain[:, :6, :6]).mean() > 5
    )  # and the floor around it is another


def test_the_command_builds_a_set_and_refuses_an_unknown_object(assets, tmp_path, monkeypatch):
    from curiosity.cli.main import app

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    out = tmp_path / "t.npz"
    r = CliRunner().invoke(
        app,
        [
            "transfer",
            "build",
            "--out",
            str(out),
            "--views",
            "2",
            "--size",
            "48",
            "--objects",
            "red_ramekin",
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["images"] == 2 and out.exists()
    assert (tmp_path / "xdg" / "curiosity" / "transfer-meshes").is_dir()
    r = CliRunner().invoke(app, ["transfer", "build", "--out", str(out), "--objects", "teapot"])
    assert r.exit_code != 0 and "teapot" in r.output
