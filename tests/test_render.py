"""``sphpoisson render``: off-screen PNGs of 2D and 3D runs, checked by reading the image back.

An image passes when it is not blank (the particles fill a good part of it in many colours of
the colormap) and when its scalar bar is there: a column inside the bar's strip runs through the
whole colormap, monotonically, from bottom to top.
"""

import importlib.util
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, subprocess_env
from sph_helpers import cli_in_process, collective_check

# pyvista (VTK) is imported by render() in the tests, not at collection: it takes seconds to load.
pytestmark = pytest.mark.skipif(importlib.util.find_spec("pyvista") is None, reason="pyvista not installed")

MPIRUN = shutil.which("mpirun") or "mpirun"
SPH = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")
BALL = os.path.join(ROOT, "cases", "ball.toml")


def _image(png):
    from PIL import Image
    img = np.asarray(Image.open(png).convert("RGB"), dtype=float) / 255.0
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img


def _colormap_index(img, shaded=False):
    """Per pixel: the position (0..1) of the nearest colour of the colormap and its distance.

    ``shaded``: compare directions in RGB space only, for lit 3D surfaces whose colours are the
    colormap's scaled by the light.
    """
    import matplotlib
    from sphpoisson.render import COLORMAP
    lut = matplotlib.colormaps[COLORMAP](np.linspace(0.0, 1.0, 256))[:, :3]
    flat = img.reshape(-1, 3)
    if shaded:
        lut = lut / np.linalg.norm(lut, axis=1, keepdims=True)
        flat = flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-9)
    d2 = ((flat[:, None, :] - lut[None, :, :]) ** 2).sum(axis=-1)
    nearest = d2.argmin(axis=1)
    return (nearest / 255.0).reshape(img.shape[:2]), np.sqrt(d2.min(axis=1)).reshape(img.shape[:2])


def _check_picture(png, shaded=False):
    from sphpoisson.render import SCALAR_BAR
    img = _image(png)
    height, width = img.shape[:2]
    bar_left = int(SCALAR_BAR["position_x"] * width)
    plot = img[:, :bar_left]
    # Not blank: a good part of the plot is painted, in many distinct colours of the colormap.
    painted = np.any(np.abs(plot - 1.0) > 0.05, axis=-1)
    assert painted.mean() > 0.15
    position, distance = _colormap_index(plot[painted][::7].reshape(-1, 1, 3), shaded)
    on_map = distance.ravel() < 0.06
    assert on_map.mean() > 0.5
    assert len(np.unique(np.round(position.ravel()[on_map], 2))) > 30
    # The scalar bar: some column of its strip runs through the whole colormap, bottom to top.
    top = height - int((SCALAR_BAR["position_y"] + SCALAR_BAR["height"]) * height)
    bottom = height - int(SCALAR_BAR["position_y"] * height)
    strip = img[top:bottom, bar_left:int((SCALAR_BAR["position_x"] + SCALAR_BAR["width"]) * width)]
    position, distance = _colormap_index(strip)
    best = np.argmax((distance < 0.03).sum(axis=0))
    column = position[:, best][distance[:, best] < 0.03][::-1]       # bottom to top
    assert len(column) > 0.6 * (bottom - top)
    assert column[0] < 0.05 and column[-1] > 0.95
    assert np.mean(np.diff(column) >= 0) > 0.95


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_render_of_a_2d_run(comm, mpi_tmp_path):
    from sphpoisson.case import load_case
    from sphpoisson.errors import CaseError
    from sphpoisson.pipeline import run
    from sphpoisson.render import render
    case = load_case(POISSON, ["particles.n=[24,24]", "particles.distribution=perturbed", "particles.eta=0.3"])
    out = mpi_tmp_path / "r"
    run(comm, case, out_dir=str(out))

    def check():
        png = render(str(out), field="error")
        assert png == str(out / "error.png")
        _check_picture(png)
        with pytest.raises(CaseError, match="--field: no point array 'nothing'"):
            render(str(out), field="nothing")
    collective_check(comm, check)


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_render_of_a_3d_run_shows_the_clipped_set(comm, mpi_tmp_path):
    from sphpoisson.case import load_case
    from sphpoisson.pipeline import run
    from sphpoisson.render import render
    out = mpi_tmp_path / "ball"
    run(comm, load_case(BALL, ["particles.n=[14,14,14]"]), out_dir=str(out))

    def check():
        png = render(str(out), field="u", png=str(mpi_tmp_path / "ball.png"))
        _check_picture(png, shaded=True)
    collective_check(comm, check)


def _ok(args, cwd):
    """stdout of ``sphpoisson *args`` run in this process (sph_helpers.cli_in_process), which must
    exit 0."""
    status, out, err = cli_in_process(args, cwd)
    assert status == 0, err
    return out


def test_render_from_the_command_line(tmp_path):
    # Through mpirun on 2 ranks (rank 0 renders and prints); the other commands in this process.
    out = tmp_path / "r"
    _ok(["run", POISSON, "--out", str(out), "--quiet", "--set", "particles.n=[16,16]"], tmp_path)
    proc = subprocess.run([MPIRUN, "-n", "2", SPH, "render", str(out), "--field", "u", "--png",
                           str(tmp_path / "u.png")], capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [f"wrote {tmp_path / 'u.png'}"]
    _check_picture(tmp_path / "u.png")
    # A directory given to --png gets <field>.png, and the message names the file written.
    pictures = tmp_path / "pictures"
    pictures.mkdir()
    assert _ok(["render", str(out), "--png", str(pictures)], tmp_path).strip() == f"wrote {pictures / 'error.png'}"
    assert sorted(os.listdir(pictures)) == ["error.png"]
    status, _, err = cli_in_process(["render", str(tmp_path)], tmp_path)
    assert status == 2 and "solution.pvtu" in err


NO_EXACT = """name = "noexact"
[particles]
n = [16, 16]
[boundary]
periodic = ["x", "y"]
[problem]
source = "sin(2*pi*x)*sin(2*pi*y)"
"""


@pytest.fixture(scope="module")
def run_without_exact(tmp_path_factory):
    """A solve without problem.exact: no u_exact nor error array, summary error null."""
    tmp = tmp_path_factory.mktemp("noexact")
    (tmp / "noexact.toml").write_text(NO_EXACT)
    out = tmp / "out"
    _ok(["run", str(tmp / "noexact.toml"), "--out", str(out), "--quiet"], tmp)
    return out


def test_render_of_a_run_without_exact_solution_draws_u_and_says_there_is_no_error(run_without_exact):
    import json
    out = run_without_exact
    assert json.loads((out / "summary.json").read_text())["error"] is None
    assert _ok(["render", str(out)], out.parent).splitlines() == [
        f"wrote {out / 'u.png'}", "  no error field: the run has no exact solution (problem.exact)"]
    _check_picture(out / "u.png")
    status, _, err = cli_in_process(["render", str(out), "--field", "error"], out.parent)
    assert status == 2
    assert "--field: no point array 'error'" in err and "no exact solution" in err


def test_view_py_of_a_run_without_exact_solution_shows_u_alone(run_without_exact):
    import ast
    import json
    from sph_helpers import paraview_batch
    out = run_without_exact
    assert "view.py" in json.loads((out / "summary.json").read_text())["files"]
    text = (out / "view.py").read_text()
    ast.parse(text)
    assert 'for array in ("u",):' in text and "no error panel" in text
    command, env, why = paraview_batch(subprocess_env())
    if command is None:
        pytest.skip(why)
    proc = subprocess.run([*command, str(out / "view.py"), "--save"], capture_output=True, text=True, timeout=300,
                          env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # Not blank: left of the scalar bar (bottom right), 256 particles of 3x3 pixels in many colours.
    u = _image(out / "view_u.png")[:, :int(0.6 * 800)]
    painted = np.abs(u - u[5, 5]).max(axis=-1) > 0.05
    assert painted.mean() > 0.003 and len(np.unique(np.round(u[painted] * 32), axis=0)) > 20
    assert not (out / "view_error.png").exists()
