"""Plain-XML sources of the intersections, and what a user needs to know of their layout.

The nets are built from these sources by `sumo_bridge.netbuild`, into the user's cache folder
(`$INTERSECT_CACHE_DIR`, else `~/.cache/intersect/networks`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SOURCES_DIR = Path(__file__).resolve().parent
"""Folder that holds the `<name>.nod.xml` and `<name>.edg.xml` sources."""


@dataclass(frozen=True)
class NetworkSpec:
    """The arms of one intersection; arm `A` has an incoming edge `A_in` and an outgoing `A_out`."""

    name: str
    arms: tuple[str, ...]

    def incoming_edge(self, arm: str) -> str:
        return f"{arm}_in"

    def outgoing_edge(self, arm: str) -> str:
        return f"{arm}_out"


NETWORKS: dict[str, NetworkSpec] = {
    "four_way": NetworkSpec("four_way", ("N", "E", "S", "W")),
    "three_way": NetworkSpec("three_way", ("E", "S", "W")),
}
