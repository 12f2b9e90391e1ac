"""Loopback emulators of the navigation devices (and their common replay base), so that
drivers can be run and tested without hardware: see :mod:`.base`."""
