import subprocess
import sys

import pytest

from pyengine import __version__
from pyengine.tools.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["--version"])
    assert ei.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("demo", "demo-data", "train", "inspect"):
        assert cmd in out


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "pyengine", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and __version__ in r.stdout


def test_native_extension_is_built_and_imported():
    import numpy as np

    from pyengine import _native

    assert _native.__version__ == __version__
    img = np.full((2, 3, 4), 200, dtype=np.uint8)
    img[..., 3] = 51
    _native.premultiply(img)
    assert img[0, 0, 0] == 40 and img[0, 0, 3] == 51
    with pytest.raises(ValueError, match="RGBA"):
        _native.premultiply(np.zeros((2, 3, 3), dtype=np.uint8))
