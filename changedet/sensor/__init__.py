"""The network's input, one thing whether it comes from a real log or from the scenario engine.

  channels.py   the BEV channels, the frame rate, and the one intensity normalisation every source applies
  poses.py      the AV2 pose table: read, checked (strictly ordered in time), interpolated
  av2.py        the real-log adapter: AV2 sweeps of one frame interval, motion-compensated, binned
  synthetic.py  the renderer: a lidar-style frame of a map around a pose, with the world around the road
  randomize.py  one sensor drawn per training frame (domain randomisation)
  stats.py      the statistics that compare a real frame with the synthetic one at its pose
                (changedet/bench/sensor_realism.py puts them side by side with the network's answers)

`frames/` (real logs, inference) and `synth/` (scenarios, training frames) both read from here.
"""
