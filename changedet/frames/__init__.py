"""Frames: the drive-log format and its reader, and every frame source (the PriorMaskMap network, PGMapNet,
the dense network, the oracle) behind one protocol, each turning a log into per-frame `FrameOutputs` (PACE
grid, vectors, class layer); one plain description per network in descriptions.py."""
