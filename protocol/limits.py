"""Size limits enforced on encode and decode (a receiver's defence against bad input)."""

from __future__ import annotations

#: Largest payload ``decode`` accepts, bytes.
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
#: Most particles in one ParticleSubset.
MAX_PARTICLES = 200_000
#: Most tiles listed in one TileMessage.
MAX_TILES = 1_000_000
#: Most tiles in a TileMessage's grid (rows * cols).
MAX_GRID_TILES = 50_000_000
#: Most points in one ``waypoints`` VehicleCommand.
MAX_WAYPOINTS = 10_000
#: Longest free-text string (details, modes, mission text fields), characters.
MAX_TEXT = 4096
#: Longest identifier (vehicle, process, filter, command ids), characters.
MAX_ID = 64
#: Deepest nesting of a plain document (mission, command params, health counters).
MAX_DEPTH = 16
#: Most nodes (scalars + containers) in one plain document.
MAX_NODES = 100_000

# --- msgpack decode limits (derived from the above; enforced before any object is built)
#: Longest msgpack bin: the largest bulk array (a full TileMessage's indices or probs).
MAX_BIN_BYTES = max(MAX_PARTICLES * 2 * 4, MAX_TILES * 4)
#: Longest msgpack str, bytes (MAX_TEXT characters of up to 4 UTF-8 bytes each).
MAX_STR_BYTES = MAX_TEXT * 4
#: Longest msgpack array (waypoint lists are the longest arrays a message carries).
MAX_ARRAY_LEN = MAX_WAYPOINTS
#: Most entries in one msgpack map (Health counters, mission tables).
MAX_MAP_LEN = 10_000
#: Most msgpack objects (scalars + containers) in one payload: a plain document's
#: MAX_NODES plus the envelope's few.
MAX_WIRE_NODES = MAX_NODES + 64
#: Deepest msgpack nesting in one payload: a plain document's MAX_DEPTH plus the envelope.
MAX_WIRE_DEPTH = MAX_DEPTH + 2

#: Zenoh's ``transport.link.rx.max_message_size`` in every config pfleet writes or
#: ships: the protocol's payload cap plus 64 KiB for Zenoh's own headers and key.
ZENOH_RX_MAX_MESSAGE_SIZE = MAX_PAYLOAD_BYTES + 64 * 1024
