"""Flight records: the report redraws from records; replay refuses bad folders with a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import main
from companion.report.replay import replay


def test_report_redraws_from_records(tmp_path: Path) -> None:
    recs = []
    for i in range(40):
        st = "ASCEND_RECORD" if i < 15 else ("DESCEND_MATCH" if i < 35 else "LANDED")
        h = i * 0.3 if i < 15 else max(0.2, 4.5 - 0.2 * (i - 15))
        rec = {"t": i / 15, "state": st, "truth": [0.1 * i if i < 15 else 1.0 - 0.05 * (i - 15), 0.0, h],
               "error_m": 0.1, "sim_t": i / 15}
        if st == "DESCEND_MATCH":
            rec["fix"] = {"consensus": 0.8}
        recs.append(rec)
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["report", str(tmp_path)]) == 0
    png = tmp_path / "landing.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_refuses_garbage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "frames.jsonl").write_text("{not json\n")
    assert main(["report", str(tmp_path)]) == 1
    assert "frames.jsonl" in capsys.readouterr().err


def test_replay_refuses_missing_or_foreign_records(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"meta\.json"):
        replay(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"camera": "fisheye", "calibration_hash": "x", "vision": {},
                                                    "store": "teach.sqlite"}))
    with pytest.raises(ValueError, match="no keyframe store"):
        replay(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"camera": "no-such-lens", "vision": {}}))
    with pytest.raises(ValueError, match=r"meta\.json"):
        replay(tmp_path)
