import os
import subprocess
import sys

import pytest

from pipeline.builtin import BuiltinError, UnknownDatasetError, generate, known


def test_unknown_name_lists_known_datasets(tmp_path):
    with pytest.raises(UnknownDatasetError) as e:
        generate("mw_hamer", tmp_path)
    for name in ("mw_hammer", "mw_hammer_mcap", "sim_pickupcup", "shapestacks_sim"):
        assert name in str(e.value) and name in known()


def test_unknown_option_names_the_accepted_ones(tmp_path):
    with pytest.raises(BuiltinError, match="episodes"):
        generate("mw_hammer", tmp_path, episods=3)


def test_no_opengl_says_what_was_tried_and_what_to_install():
    code = (
        "import mujoco\n"
        "from pipeline.builtin.render import make_renderer, RenderBackendError\n"
        "try:\n"
        "    make_renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8)\n"
        "except RenderBackendError as e:\n"
        "    print('ERR', e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glx"  # no X display here: this backend cannot work
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("ERR"))
    assert "MUJOCO_GL='glx'" in line and "MUJOCO_GL='egl'" in line and "MUJOCO_GL='osmesa'" in line
    assert "rerun with MUJOCO_GL=" in line or "apt-get install" in line


def test_cli_data_rejects_unknown_dataset(capsys):
    from pipeline.cli import main

    assert main(["data", "--dataset", "no_such_dataset"]) == 2
    err = capsys.readouterr().err
    assert "mw_hammer" in err and "shapestacks_sim" in err
