"""`unidepth-jax convert`: the converter as a subcommand, one parser with `python -m`."""

import subprocess
import sys
from pathlib import Path

import pytest

from unidepth_jax import cli


def test_convert_is_listed_and_has_help(capsys):
    assert cli.main(["--help"]) == 0
    assert "convert" in capsys.readouterr().out
    assert cli.main(["convert", "--help"]) == 0
    out = capsys.readouterr().out
    assert "usage: unidepth-jax convert" in out and "--to-torch" in out and "--dtype" in out


def test_convert_reaches_the_converters_validation(tmp_path, capsys):
    """A missing source and a missing OUT stop with the converter's own message, exit 2."""
    out = tmp_path / "out"
    assert cli.main(["convert", str(tmp_path / "nope"), str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("unidepth-jax convert: error: source ") and "does not exist" in err
    assert cli.main(["convert", str(tmp_path / "nope")]) == 2
    assert "missing OUT" in capsys.readouterr().err
    assert not out.exists()


def test_console_script_and_python_m_share_the_parser():
    """The installed `unidepth-jax` script and `python -m unidepth_jax.convert` print the same
    help (only the program name differs: both are `unidepth-jax convert`)."""
    script = Path(sys.executable).with_name("unidepth-jax")
    if not script.is_file():
        pytest.skip("the unidepth-jax console script is not installed in this environment")
    run = dict(capture_output=True, text=True, timeout=120)
    a = subprocess.run([str(script), "convert", "--help"], **run)
    b = subprocess.run([sys.executable, "-m", "unidepth_jax.convert", "--help"], **run)
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert a.stdout == b.stdout and "--to-torch" in a.stdout
