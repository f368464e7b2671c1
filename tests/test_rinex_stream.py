"""RINEX files are validated as a stream: an absurd file is refused early (before it is read),
and the first bad line stops the scan. Memory is measured in scripts/bench_reader_memory.py."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from urbannav_gtsam.gnss import rinex
from urbannav_gtsam.gnss.rinex import RinexError, read_rinex

TST = "urbannav_hk_tst_20190428"


def _header(shared_data: Path) -> bytes:
    text = (shared_data / TST / "gnss" / "COM3_190428_124409.obs").read_bytes()
    return text[: text.index(b"END OF HEADER") + len(b"END OF HEADER\n")]


def test_a_file_above_the_size_limit_is_refused_unread(tmp_path):
    big = tmp_path / "huge.obs"
    with big.open("wb") as f:  # sparse: 3 GB on paper, nothing on disk
        f.write(
            b"     3.03           OBSERVATION DATA    M: Mixed            RINEX VERSION / TYPE\n"
        )
        f.truncate(3 * 1024**3)
    t0 = time.perf_counter()
    with pytest.raises(RinexError, match="larger than the 128 MB"):
        read_rinex([big], [big])
    assert time.perf_counter() - t0 < 5.0  # refused from its size, not after reading 3 GB


def test_a_line_without_end_is_refused_at_once(tmp_path, shared_data):
    p = tmp_path / "one_line.obs"
    p.write_bytes(_header(shared_data) + b"> 2019  4 28 12 44 33.9970000  0  8" + b"9" * 5_000_000)
    with pytest.raises(RinexError, match="line longer than") as exc:
        rinex._validate(p, "obs", False)
    assert exc.value.line is not None


def test_the_first_bad_line_stops_the_scan(tmp_path, shared_data):
    obs = (
        (shared_data / TST / "gnss" / "COM3_190428_124409.obs")
        .read_bytes()
        .splitlines(keepends=True)
    )
    end = next(i for i, ln in enumerate(obs) if b"END OF HEADER" in ln)
    bad = obs[: end + 3] + [b"this is not RINEX\n"] + obs[end + 3 :] * 3
    p = tmp_path / "bad.obs"
    p.write_bytes(b"".join(bad))
    with pytest.raises(RinexError) as exc:
        rinex._validate(p, "obs", False)
    assert exc.value.line == end + 4


def test_streamed_scan_reads_the_real_files(shared_data):
    gnss = shared_data / TST / "gnss"
    hdr, dropped = rinex._validate(gnss / "COM3_190428_124409.obs", "obs", False)
    assert (
        hdr.first_epoch[:4] == (2019, 4, 28, 12)
        and hdr.last_epoch[:5] == (2019, 4, 28, 13, 13)
        and not dropped
    )
    for nav in ("hksc1180.19n", "hksc1180.19b"):
        rinex._validate(gnss / nav, "nav", False)
