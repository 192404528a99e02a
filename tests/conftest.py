"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

from drarl_sumo import nets

_FAKE_NETCCFG = """<?xml version="1.0" encoding="UTF-8"?>
<netconvertConfiguration>
    <output><output-file value="intersection.net.xml"/></output>
</netconvertConfiguration>
"""

_FAKE_NET = """<?xml version="1.0" encoding="UTF-8"?>
<!-- generated on 2025-01-01T00:00:00 by a test fixture -->
<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="-100.00,-100.00,100.00,100.00"/>
    <edge id="W2C" from="W" to="C"><lane id="W2C_0" index="0" speed="13.89" length="100.00"
        shape="-100.00,-1.60 0.00,-1.60"/></edge>
    <edge id="C2E" from="C" to="E"><lane id="C2E_0" index="0" speed="13.89" length="100.00"
        shape="0.00,-1.60 100.00,-1.60"/></edge>
</net>
"""


@pytest.fixture
def fake_nets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Point :data:`drarl_sumo.nets.NETS_DIR` at a tmp folder holding one tiny fake net.

    The folder holds ``intersection/intersection.netccfg`` and ``intersection/intersection.net.xml``,
    so ``nets.get_net("intersection").sha256`` works without the real networks being built.

    Returns:
        The fake ``sumo_nets`` folder.
    """
    root = tmp_path / "fake_sumo_nets"
    folder = root / "intersection"
    folder.mkdir(parents=True)
    (folder / "intersection.netccfg").write_text(_FAKE_NETCCFG)
    (folder / "intersection.net.xml").write_text(_FAKE_NET)
    monkeypatch.setattr(nets, "NETS_DIR", root)
    return root
