"""scdmpc info and the log reader: complete, truncated, empty and non-MCAP files."""

import pytest

from common.config import build_config
from common.scenario import formation
from deploy.cli import main
from deploy.fleet.launch import run_fleet
from deploy.logs.reader import read_log

pytestmark = pytest.mark.xdist_group("fleet")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet")
    cfg = build_config({}, [])
    run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True)
    return out / "run.mcap"


def test_info_lists_channels_links_and_the_run(log, capsys):
    assert main(["info", str(log)]) == 0
    text = capsys.readouterr().out
    for word in ("duration:", "controller scdmpc", "3 vehicles", "link=eth", "link=wifi", "/lab/step",
                 "chunk and message indexes"):
        assert word in text


def test_a_truncated_log_is_read_up_to_the_cut(log, tmp_path, capsys):
    full_info, full = read_log(log)
    raw = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.7)])
    info, msgs = read_log(cut)
    assert info.truncated and not full_info.truncated
    assert 0 < len(msgs) < len(full)
    assert all(m.error is None for m in msgs if m.encoding == "msgpack")
    assert main(["info", str(cut)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all"])
def test_empty_and_foreign_files_give_one_line(tmp_path, capsys, content):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    assert main(["info", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not an MCAP file" in err
