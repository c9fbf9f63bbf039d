"""A long live view stays bounded: ``uav view --memory-limit`` reaches the spawned Rerun viewer
(``rerun.spawn(memory_limit=...)``) and the web viewer's server (``--server-memory-limit``); a
value Rerun would not read is a usage error before anything starts.  A live recording's file
goes without Rerun's footer (its chunk manifest, held in memory until the end, grew a soak's
recorder ~55 MB per vehicle hour): the file still reads back, every row."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from gcs import sources
from uav_cli import app


def test_new_recording_passes_the_limit_to_spawn(monkeypatch, tmp_path):
    import rerun as rr

    calls: list[dict] = []
    monkeypatch.setattr(rr, "spawn", lambda **kw: calls.append(kw))
    monkeypatch.setattr(rr, "GrpcSink", lambda *a, **kw: rr.FileSink(str(tmp_path / "viewer.rrd")))
    sources.new_recording(spawn=True, memory_limit="500MB")
    (kw,) = calls
    assert kw["memory_limit"] == "500MB" and kw["server_memory_limit"] == "500MB" and kw["connect"] is False


def test_view_cli_default_and_option_reach_the_recording(monkeypatch):
    seen: list[str] = []
    footers: list[bool] = []

    def fake(**kw):
        seen.append(kw["memory_limit"])
        footers.append(kw["footer"])
        raise RuntimeError("stop before listening")

    monkeypatch.setattr(sources, "new_recording", fake)
    runner = CliRunner()
    r = runner.invoke(app, ["view", "--spawn", "--memory-limit", "750MiB", "--duration", "0"])
    assert r.exit_code == 1 and "stop before listening" in r.output
    r = runner.invoke(app, ["view", "--spawn", "--duration", "0"])
    assert r.exit_code == 1
    assert seen == ["750MiB", sources.VIEWER_MEMORY_LIMIT]
    assert footers == [False, False]  # live: no footer


def test_a_live_file_has_no_footer_and_reads_back(monkeypatch, tmp_path):
    import rerun as rr

    from tests.rerun_browser import rrd_row_counts

    made: list[dict] = []
    real = rr.FileSink
    monkeypatch.setattr(rr, "FileSink", lambda path, **kw: (made.append(kw), real(path, **kw))[1])
    path = tmp_path / "live.rrd"
    rec = sources.new_recording(save=path, footer=False)
    for i in range(50):
        rr.set_time("sim_time", duration=0.1 * i, recording=rec)
        rr.log("distance", rr.Scalars(float(i)), recording=rec)
        rec.flush()
    rec.disconnect()
    assert made == [{"write_footer": False}]
    assert rrd_row_counts(path)["/distance"] == 50
    sources.new_recording(save=tmp_path / "tlog.rrd")  # a tlog's conversion (bounded) keeps its footer
    assert made[-1] == {"write_footer": True}


def test_web_viewer_server_gets_the_limit(monkeypatch):
    started: list[list[str]] = []

    class Group:
        def start(self, name, cmd):
            started.append(cmd)

    monkeypatch.setattr(sources, "_wait_tcp", lambda port, timeout_s: None)
    sources.WebViewer(19090, 19876, Group(), memory_limit="2GiB")
    (cmd,) = started
    assert cmd[cmd.index("--server-memory-limit") + 1] == "2GiB"


@pytest.mark.parametrize("bad", ["bogus", "1 gigabyte", "-5GB", ""])
def test_a_bad_limit_is_a_usage_error(bad):
    r = CliRunner().invoke(app, ["view", "--spawn", "--memory-limit", bad, "--duration", "0"])
    assert r.exit_code == 2 and "--memory-limit" in r.output
    with pytest.raises(ValueError):
        sources.check_memory_limit(bad)
