"""The serial tests' lanes (tests/conftest.py): every `serial` test names a known lane, which
`make test` turns into its pytest-xdist group, so that two tests of one lane never run at once."""
from __future__ import annotations

import pytest

from conftest import SERIAL_LANES, serial_group


def test_a_serial_marker_names_a_known_lane():
    assert [serial_group((lane,)) for lane in SERIAL_LANES] == ["serial-chain", "serial-link"]
    for bad in ((), ("chains",), ("chain", "link")):
        with pytest.raises(ValueError, match="expected serial"):
            serial_group(bad)

