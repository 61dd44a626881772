import json

from pyengine.tools.cli import main


def test_bench_stream_reports_its_figures(tmp_path, capsys):
    rc = main(["bench", "stream", "--frames", "10", "--long-factor", "2", "--workdir", str(tmp_path), "--json",
               "--quiet"])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("fps_end_to_end", "fps_codec_only", "ratio_to_ceiling", "peak_rss_mb", "stages_ms"):
        assert k in out
    assert out["fps_codec_only"] > 0 and out["fps_end_to_end"] > 0
    assert out["ratio_to_ceiling"] == round(out["fps_end_to_end"] / out["fps_codec_only"], 4)
    assert set(out["stages_ms"]) == {"decode", "track", "transfer", "composite", "encode"}
    assert out["long"]["frames"] == 20 and out["peak_rss_mb"] > 0


def test_bench_compose_json(capsys):
    assert main(["bench", "compose", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["speedup_vs_reference"] > 0
    assert all("ms_per_face" in v for v in out["backends"].values())


def test_bench_transfer_json(tmp_path, capsys):
    assert main(["bench", "transfer", "--frames", "4", "--workdir", str(tmp_path), "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    for mode in ("clone", "reshape"):
        m = out["modes"][mode]
        assert m["frames"] == 4 and m["ms_median"] > 0 and m["reference_ms_median"] > 0
