"""The README's first command, end to end on the built-in demo data (short videos)."""

import json

import pytest

from pyengine.tools.cli import main

from .videos import probe


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "-o", str(out), "--frames", "12", "--quiet"]) == 0
    return out


def test_demo_writes_subjects_models_video_and_sheet(demo, capsys):
    summary = json.loads((demo / "summary.json").read_text())
    assert len(summary["subjects"]) >= 6
    for name, s in summary["subjects"].items():
        assert (demo / "subjects" / name / "000.png").exists() and (demo / "subjects" / name / "015.pts").exists()
        assert main(["inspect", s["model"], "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert sorted(info["components"]) == sorted(["right_eye", "left_eye", "nose", "mouth", "face"])
    src = demo / "subjects" / "alice" / "performance.mp4"
    got, n_audio, _, size = probe(demo / "demo.mp4")
    want, n_audio_in, _, size_in = probe(src)
    assert got == want and len(got) == 12  # every frame, same timestamps
    assert n_audio == n_audio_in and size == size_in == (640, 480)
    assert summary["video"]["tracked"] >= 10
    assert (demo / "sheet.png").stat().st_size > 10_000


def test_readme_python_example_runs(demo, tmp_path, monkeypatch):
    """The README's embedding example, verbatim, against the demo's output."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme.split("## Embedding", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 12
    (tmp_path / "demo_out").symlink_to(demo)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    got, _, _, _ = probe(tmp_path / "alice_as_ogre.mp4")
    want, _, _, _ = probe(demo / "subjects" / "alice" / "performance.mp4")
    assert got == want
