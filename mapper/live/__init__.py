"""``mapper live``: the vehicle's devices, read by their drivers, into the one pipeline and
the map service."""
