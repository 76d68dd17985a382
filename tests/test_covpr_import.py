"""``import covpr`` (and its training / evaluation modules) never imports the renderer or OpenGL."""

import subprocess
import sys


def test_covpr_does_not_import_pyrender_or_opengl():
    code = (
        "import sys, covpr, covpr.cli, covpr.training.trainer, covpr.evaluation.evaluate, covpr.commands.train, "
        "covpr.commands.eval\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('pyrender', 'OpenGL', 'trimesh') "
        "or m.startswith('covpr_sim.render'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout


def test_plain_import_is_light():
    code = "import sys, covpr; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
