"""Hostile input, class 4: broken windows lines. Each is one error naming the file and line."""

from __future__ import annotations

import json

import pytest
from hostile_helpers import cnmnet_cli, good_shard, run

from cnmnet.data import WindowDataset, read_windows
from cnmprep.errors import DatasetError

GOOD = {"scan": "room", "shard": "room.h5", "ref": 10, "sources": [20, 0], "split": "test"}


def _line(**changes):
    record = {**GOOD, **changes}
    return json.dumps({k: v for k, v in record.items() if v is not ...}).encode()


BROKEN = {
    "non-UTF-8": (b'{"scan": "r\xff\xfeom", "ref": 1}', "line 2: not UTF-8 text"),
    "nested": (b"[" * 100_000 + b"]" * 100_000, "line 2: JSON nested too deeply"),
    "nested object": (b'{"a":' * 50_000 + b"1" + b"}" * 50_000, "line 2: JSON nested too deeply"),
    "ref true": (_line(ref=True), "line 2: 'ref' must be a frame id, got True"),
    "source bool": (_line(sources=[20, False]), "line 2: 'sources' must be a list of frame ids"),
    "source is ref": (_line(sources=[20, 10]), "line 2: source frame 10 is the reference itself"),
    "repeated source": (_line(sources=[20, 20]), "line 2: 'sources' lists a frame twice"),
    "scan path": (_line(scan="../../etc"), "line 2: scan name '../../etc' is not allowed"),
    "scan number": (_line(scan=7), "line 2: scan name must be a string, got int"),
    "shard not str": (_line(shard=["x"]), "line 2: 'shard' must be a string"),
    "not object": (b"[1, 2]", "line 2: expected a JSON object, got list"),
    "no ref": (_line(ref=...), "line 2"),
    "missing sources": (_line(sources=...), "line 2: missing key(s) sources"),
    "truncated": (_line()[:-5], "line 2: not valid JSON"),
    "long line": (b'{"scan": "' + b"a" * (2 << 20) + b'"}', "line 2: 2097164 bytes"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_windows_line_names_file_and_line(tmp_path, name):
    data, needle = BROKEN[name]
    path = tmp_path / "w.jsonl"
    path.write_bytes(_line() + b"\n" + data + b"\n")
    if name == "no ref":  # a later line without ref is not a header: it must be refused
        with pytest.raises(DatasetError, match="line 2: missing key"):
            read_windows(path)
        return
    with pytest.raises(DatasetError) as err:
        read_windows(path)
    assert str(err.value).startswith(f"{path}: ") and needle in str(err.value), str(err.value)
    res = run(cnmnet_cli, ["evaluate", "--baseline", "constant-median", "--median", "2", "--windows", str(path)])
    assert res.exit_code == 1 and needle in res.output and "Traceback" not in res.output, res.output


def test_a_window_whose_scan_is_not_its_shards_scan_is_refused(tmp_path):
    good_shard(tmp_path / "room.h5", frames=3)
    path = tmp_path / "w.jsonl"
    path.write_bytes(_line(scan="kitchen") + b"\n")
    with pytest.raises(DatasetError, match=r"line 1: window of scan 'kitchen' names the shard .*room.h5 of scan "
                                           r"'room'"):
        WindowDataset(path)
    path.write_bytes(_line() + b"\n")
    assert len(WindowDataset(path)) == 1
