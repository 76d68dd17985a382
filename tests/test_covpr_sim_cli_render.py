import pytest
import trimesh

from covpr_sim.imageio import read_depth, read_rgb


@pytest.fixture(scope="module")
def room_ply(tmp_path_factory):
    room = trimesh.creation.box([10, 10, 3])
    room.invert()  # normals face inward: we look at the walls from inside
    room.apply_translation([0, 0, 1.5])
    room.visual.face_colors = [200, 120, 60, 255]
    path = tmp_path_factory.mktemp("mesh") / "room.ply"
    room.export(path)
    return path


@pytest.mark.gl
def test_render_writes_rgb_and_millimetre_depth(cli, room_ply, tmp_path):
    out, depth = tmp_path / "v.png", tmp_path / "d.png"
    r = cli("covpr-sim", "render", str(room_ply), "--pose", "1,0,1,0", "--out", str(out), "--depth", str(depth),
            "--width", "48", "--height", "32")
    assert r.returncode == 0, r.stderr
    rgb, d = read_rgb(out), read_depth(depth)
    assert rgb.shape == (32, 48, 3) and d.shape == (32, 48)
    assert abs(float(d[15:17, 23:25].mean()) - 4.0) < 0.01
    assert rgb.mean() > 10


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--pose", "1,2,3"], "--pose"),
        (["--pose", "a,b,c,d"], "--pose"),
        (["--pose", "0,0,1,0", "--width", "0"], "width"),
        (["--pose", "0,0,1,0", "--hfov-deg", "180"], "hfov_deg"),
        (["--pose", "0,0,1,0", "--width", "abc"], "width"),
    ],
)
def test_bad_input_exits_2_with_one_line(cli, room_ply, tmp_path, args, needle):
    r = cli("covpr-sim", "render", str(room_ply), "--out", str(tmp_path / "v.png"), *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "v.png").exists()


def test_missing_and_unreadable_mesh_exit_2(cli, tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"not a glb at all")
    for mesh, needle in ((tmp_path / "nope.obj", "no such file"), (bad, "cannot read")):
        r = cli("covpr-sim", "render", str(mesh), "--pose", "0,0,1,0", "--out", str(tmp_path / "v.png"))
        assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
