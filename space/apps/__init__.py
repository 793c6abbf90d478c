"""Applications: the ``space`` command, the demo, the benches, replay and watch.

The top layer: it may import every other layer; nothing imports it.
"""
