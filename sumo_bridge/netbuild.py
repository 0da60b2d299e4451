"""Builds the SUMO nets from the plain-XML sources in `networks/`, into a content-addressed cache.

One source pair per intersection; the centre node's junction type is set at build time, so every
variant (the one the Python controllers drive on, and one per SUMO right-of-way rule) shares the same
geometry. A built net is named by a hash of its inputs, so a changed source or option is rebuilt and an
unchanged one is reused.
"""
from __future__ import annotations

import hashlib
from importlib import metadata
import os
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from networks import NETWORKS, SOURCES_DIR
from sumo_bridge.errors import NetworkError
from sumo_bridge.sumo_home import binary

JUNCTION_TYPES: tuple[str, ...] = ("priority", "right_before_left", "allway_stop", "traffic_light")
"""Junction types a net can be built with. Never `unregulated`: SUMO checks no junction collisions there."""

CENTRE_NODE = "C"

NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--no-turnarounds",
    "--offset.disable-normalization",
    # Turns keep the road's speed limit: the paper's vehicles may cross at v_max on every path, and
    # SUMO's own baselines must not be slowed by a limit the Python controllers do not have.
    "--junctions.limit-turn-speed", "-1",
    "--tls.default-type", "actuated",
)

CACHE_ENV = "INTERSECT_CACHE_DIR"


def default_cache_dir() -> Path:
    """Where built nets are kept: $INTERSECT_CACHE_DIR, else the user's cache folder ($XDG_CACHE_HOME,
    or ~/.cache) under intersect/networks, so that an installed, read-only suite still works."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "intersect" / "networks"
TILE_SPACING_M = 500.0
"""Distance between the centres of neighbouring copies in a tiled net [m]."""


def copy_prefix(copy: int, copies: int) -> str:
    """Prefix of the node and edge ids of one copy in a net of `copies` copies ('' for a single one)."""
    return "" if copies == 1 else f"c{copy}_"


def copy_offset_m(copy: int, copies: int) -> tuple[float, float]:
    """Where copy `copy` of a tiled net is centred [m]; copies fill a square grid row by row."""
    cols = max(1, int(np.ceil(np.sqrt(copies))))
    return ((copy % cols) * TILE_SPACING_M, (copy // cols) * TILE_SPACING_M)


def _tiled(root: ET.Element, tag: str, copies: int, coords: bool) -> bytes:
    out = ET.Element(root.tag)
    for c in range(copies):
        prefix, (ox, oy) = copy_prefix(c, copies), copy_offset_m(c, copies)
        for el in root.findall(tag):
            el = ET.fromstring(ET.tostring(el))
            for attr in ("id", "from", "to"):
                if el.get(attr) is not None:
                    el.set(attr, prefix + el.get(attr))
            if coords:
                el.set("x", repr(float(el.get("x")) + ox))
                el.set("y", repr(float(el.get("y")) + oy))
            out.append(el)
    return ET.tostring(out, encoding="utf-8", xml_declaration=True)


def source_files(network: str) -> tuple[Path, Path]:
    """The node and edge files of a network; raises NetworkError for an unknown name or missing file."""
    if network not in NETWORKS:
        raise NetworkError(f"unknown network '{network}' (known: {', '.join(sorted(NETWORKS))})")
    files = (SOURCES_DIR / f"{network}.nod.xml", SOURCES_DIR / f"{network}.edg.xml")
    for path in files:
        if not path.is_file():
            raise NetworkError(f"network source file missing: {path}")
    return files


def _nodes_with_type(nod_file: Path, junction_type: str, copies: int = 1) -> bytes:
    tree = ET.parse(nod_file)
    centre = tree.getroot().find(f"node[@id='{CENTRE_NODE}']")
    if centre is None:
        raise NetworkError(f"{nod_file} has no centre node '{CENTRE_NODE}'")
    centre.set("type", junction_type)
    if copies == 1:
        return ET.tostring(tree.getroot(), encoding="utf-8", xml_declaration=True)
    return _tiled(tree.getroot(), "node", copies, coords=True)


def build_key(network: str, junction_type: str, copies: int = 1) -> str:
    """Hash of everything a built net depends on: sources, junction type, copies, options, SUMO version."""
    nod, edg = source_files(network)
    digest = hashlib.sha256()
    for part in (nod.read_bytes(), edg.read_bytes(), junction_type.encode(), str(copies).encode(),
                 " ".join(NETCONVERT_OPTIONS).encode(),
                 metadata.version("eclipse-sumo").encode()):
        digest.update(part)
    return digest.hexdigest()[:12]


def run_netconvert(network: str, junction_type: str, out_file: Path, copies: int = 1) -> None:
    """Run netconvert for one network and junction type, writing `out_file` (not atomic)."""
    if junction_type not in JUNCTION_TYPES:
        raise NetworkError(f"unknown junction type '{junction_type}' (known: {', '.join(JUNCTION_TYPES)})")
    nod, edg = source_files(network)
    with tempfile.TemporaryDirectory() as tmp:
        typed_nodes = Path(tmp) / nod.name
        typed_nodes.write_bytes(_nodes_with_type(nod, junction_type, copies))
        edges = edg
        if copies > 1:
            edges = Path(tmp) / edg.name
            edges.write_bytes(_tiled(ET.parse(edg).getroot(), "edge", copies, coords=False))
        cmd = [str(binary("netconvert")), "-n", str(typed_nodes), "-e", str(edges), *NETCONVERT_OPTIONS,
               "-o", str(out_file), "--no-warnings"]
        done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise NetworkError(f"netconvert failed for {network}/{junction_type}: {last}")


def net_file(network: str, junction_type: str = "priority", cache_dir: Path | None = None, copies: int = 1) -> Path:
    """Path of the built net, building it first if the cache has no net for the current inputs.

    With `copies` > 1 the net holds that many disjoint copies of the intersection, ids prefixed by
    `copy_prefix`, centred at `copy_offset_m`: one simulation then runs that many episodes at once.
    """
    cache = default_cache_dir() if cache_dir is None else cache_dir
    tag = "" if copies == 1 else f"x{copies}."
    target = cache / f"{network}.{junction_type}.{tag}{build_key(network, junction_type, copies)}.net.xml"
    if target.is_file():
        return target
    try:
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=cache, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as exc:
        raise NetworkError(f"net cache {cache} cannot be written ({exc.strerror or exc}); set {CACHE_ENV} "
                           f"to another folder") from exc
    os.close(fd)
    try:
        run_netconvert(network, junction_type, Path(tmp_name), copies)
        os.replace(tmp_name, target)
    finally:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
    return target
