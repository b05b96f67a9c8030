"""The Shenzhen SUMO network: built from the paper's own node/link data, read back as plain data.

- :mod:`sumo_net.data` finds and verifies the data directory.
- :mod:`sumo_net.build` converts ``NODES.mat``/``LINKS.mat`` into a SUMO network.
- :mod:`sumo_net.network` is the plain-data :class:`Network` every other layer uses.
- :mod:`sumo_net.binaries` locates SUMO's executables inside the ``eclipse-sumo`` wheel.
"""

from sumo_net.network import Network, load_network

__all__ = ["Network", "load_network"]
