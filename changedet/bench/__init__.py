"""Everything scored against the truth: change metrics, the change and model benchmarks, the demo and
validation pictures. No stage of the flow imports this package."""
