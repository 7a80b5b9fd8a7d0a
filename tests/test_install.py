"""The install scripts bring every Debian package the program loads onto a fresh Debian 12 machine.

A machine that was used for a while has packages installed by hand, and tests pass there even
when ``scripts/install`` forgets one.  These tests ask ``dpkg -S`` which package owns every file
a sphpoisson process loads (Python modules, shared libraries, including the OpenGL drivers an
off-screen render opens, the ``.pth`` files that put packages on ``sys.path``, the MPI launcher)
and require each owner to be on a fresh image (``tests/data/debian12-fresh-image-packages.txt``,
the package list of a new machine) or in apt's dependency closure of ``scripts/apt-packages``.
"""

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env

pytestmark = pytest.mark.skipif(shutil.which("dpkg") is None or shutil.which("apt-cache") is None,
                                reason="not a Debian system: no dpkg to ask")

FRESH_IMAGE = os.path.join(ROOT, "tests", "data", "debian12-fresh-image-packages.txt")
APT_PACKAGES = os.path.join(ROOT, "scripts", "apt-packages")

# Run in a fresh interpreter of the test environment: import every module of the package and its
# dependencies, render off screen (VTK opens the EGL/Mesa drivers only then), and print the files
# the process loaded from outside the venv.
_PROBE = r"""
import importlib, json, os, pkgutil, site, sys
before = set(sys.modules)
import sphpoisson
for m in pkgutil.walk_packages(sphpoisson.__path__, "sphpoisson."):
    if not m.name.endswith("__main__"):
        importlib.import_module(m.name)
for name in ("petsc4py.PETSc", "mpi4py.MPI", "scipy.spatial", "scipy.sparse", "meshio",
             "matplotlib.pyplot", "pyvista"):
    importlib.import_module(name)
import pyvista
plotter = pyvista.Plotter(off_screen=True, window_size=(64, 64))
plotter.add_mesh(pyvista.Sphere())
plotter.screenshot(return_img=True)
paths = {getattr(m, "__file__", None) for k, m in list(sys.modules.items()) if k not in before}
with open("/proc/self/maps") as f:     # before close(): closing the window unloads the driver
    paths |= {line.split()[-1] for line in f if ".so" in line and "/" in line}
plotter.close()
tops = {k.split(".")[0] for k in sys.modules if len(k.split(".")[0]) > 3}
for d in set(site.getsitepackages()) | {"/usr/lib/python3/dist-packages"}:
    if os.path.isdir(d):
        for fn in os.listdir(d):
            p = os.path.join(d, fn)
            if fn.endswith(".pth") and not fn.endswith("-nspkg.pth"):
                text = open(p, errors="replace").read()
                if "sys.path" in text and any(t in fn + text for t in tops):
                    paths.add(p)
print(json.dumps(sorted(p for p in paths if p and p.startswith(("/usr/", "/lib", "/etc/")))))
"""


def _loaded_system_files():
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=300,
                         env=subprocess_env(VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow"), check=True)
    files = json.loads(out.stdout.strip().splitlines()[-1])
    launcher = shutil.which("mpirun")
    if launcher:
        files.append(os.path.realpath(launcher))
    return files


def _owners(files):
    """{file: package} from ``dpkg -S``; dpkg may record a path under /lib or /usr/lib (and by
    the name of a symlink or of its target), so every spelling is asked, in one call."""
    spellings = {}
    for f in files:
        for candidate in (f, os.path.realpath(f)):
            for alias in (candidate, candidate.replace("/usr/lib/", "/lib/", 1)):
                spellings.setdefault(alias, f)
    out = subprocess.run(["dpkg", "-S", *spellings], capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        package, _, path = line.partition(": ")
        if path in spellings:
            found.setdefault(spellings[path], package.split(",")[0].split(":")[0].strip())
    return found


def _script_packages(drop=()):
    with open(APT_PACKAGES) as f:
        names = [line.split("#")[0].strip() for line in f]
    return [n for n in names if n and n not in drop]


def _dependency_closure(packages):
    """The installed packages apt would pull in for ``packages`` (Depends and Pre-Depends)."""
    out = subprocess.run(["apt-cache", "depends", "--recurse", "--installed", "--no-recommends",
                          "--no-suggests", "--no-conflicts", "--no-breaks", "--no-replaces",
                          "--no-enhances", *packages], capture_output=True, text=True, check=True).stdout
    closure = set(packages)
    for line in out.splitlines():
        line = line.strip().lstrip("|")
        if line.startswith(("Depends:", "PreDepends:", "Pre-Depends:")):
            line = line.split(":", 1)[1]
        closure.add(line.strip().strip("<>").split(":")[0])
    return closure


def _fresh_image():
    with open(FRESH_IMAGE) as f:
        return {line.strip().split(":")[0] for line in f if line.strip()}


@pytest.fixture(scope="module")
def owners():
    owners = _owners(_loaded_system_files())
    assert owners, "dpkg owns none of the files the program loads: the probe is broken"
    return owners


def _missing(owners, drop=()):
    covered = _fresh_image() | _dependency_closure(_script_packages(drop))
    return {pkg: f for f, pkg in owners.items() if pkg not in covered}


def test_every_debian_package_the_program_loads_is_installed_by_the_scripts(owners):
    missing = _missing(owners)
    assert not missing, ("used by the program but not installed by scripts/apt-packages nor on a "
                         "fresh image: " + ", ".join(f"{p} (owns {f})" for p, f in sorted(missing.items())))


def test_the_solver_stack_comes_from_the_listed_packages(owners):
    # The probe really sees the Debian stack: PETSc's library, petsc4py's .pth, mpirun and Mesa.
    packages = set(owners.values())
    assert {"python3-petsc4py", "python3-petsc4py-real3.18", "openmpi-bin", "libgl1-mesa-dri"} <= packages
    assert any(pkg.startswith("libpetsc-real3.18") for pkg in packages)


def test_dropping_the_package_that_owns_petsc4py_pth_is_caught(owners):
    missing = _missing(owners, drop=("python3-petsc4py",))
    assert set(missing) == {"python3-petsc4py"}
    assert missing["python3-petsc4py"].endswith("petsc4py.pth")
