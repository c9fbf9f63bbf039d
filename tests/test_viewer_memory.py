"""A long live view stays bounded: ``uav view --memory-limit`` reaches the spawned Rerun viewer
(``rerun.spawn(memory_limit=...)``) and the web viewer's server (``--server-memory-limit``); a
value Rerun would not read is a usage error before anything starts."""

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

    def fake(**kw):
        seen.append(kw["memory_limit"])
        raise RuntimeError("stop before listening")

    monkeypatch.setattr(sources, "new_recording", fake)
    runner = CliRunner()
    r = runner.invoke(app, ["view", "--spawn", "--memory-limit", "750MiB", "--duration", "0"])
    assert r.exit_code == 1 and "stop before listening" in r.output
    r = runner.invoke(app, ["view", "--spawn", "--duration", "0"])
    assert r.exit_code == 1
    assert seen == ["750MiB", sources.VIEWER_MEMORY_LIMIT]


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
