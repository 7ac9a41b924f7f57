"""Frames: the drive-log format and its reader, and every frame source (the PriorMaskMap network, PGMapNet,
the oracle) behind one protocol, each turning a log into per-frame `FrameOutputs` (PACE grid, vectors)."""
