"""drivers.eds: one parse per EDS file, each node's dictionary equal to canopen's own parse."""

from __future__ import annotations

from pathlib import Path

import canopen
import pytest

from drivers.eds import _variables, object_dictionary

EDS = sorted((Path(__file__).resolve().parents[2] / "configs" / "eds").glob("*.eds"))


def _entries(od: canopen.ObjectDictionary) -> list[tuple[object, ...]]:
    return [(v.index, v.subindex, v.name, v.data_type, v.access_type, v.default, getattr(v, "value", None),
             v.relative, v.default_raw, v.min, v.max, v.unit, v.factor) for v in _variables(od)]


@pytest.mark.parametrize("path", EDS, ids=lambda p: p.name)
def test_every_node_equals_a_fresh_canopen_parse(path: Path) -> None:
    assert EDS, "no EDS files shipped"
    for node in (1, 2, 5, 14, 127):
        ours, ref = object_dictionary(path, node), canopen.import_od(str(path), node_id=node)
        assert _entries(ours) == _entries(ref)
        assert ours.node_id == ref.node_id
    # the relative entries (COB-IDs) really differ per node: the test above would see a shared copy
    cob = {n: object_dictionary(path, n)[0x1800][1].default for n in (2, 3)}
    assert cob[3] - cob[2] == 1


def test_a_changed_file_is_parsed_again(tmp_path: Path) -> None:
    p = tmp_path / "d.eds"
    p.write_text(EDS[0].read_text())
    before = object_dictionary(p, 4)
    assert object_dictionary(p, 4) is before  # shared while the file is unchanged
    p.write_text(EDS[0].read_text().replace("[1000]", "[1000]\n", 1) + "\n")
    assert object_dictionary(p, 4) is not before
