"""Datagram transports that carry MAVLink bytes: UDP, an in-memory pair for deterministic tests, and Zenoh
(`link.zenoh_transport`, imported on demand).  Shared by agents and gcs, which never import each other: this package knows nothing of MAVLink."""
from link.transport import Address, DatagramTransport, MemoryNetwork, TransportError, UdpTransport

__all__ = ["Address", "DatagramTransport", "MemoryNetwork", "TransportError", "UdpTransport"]
