"""Training machinery for the `train` stage: schedule (seeded batch order),
loop (two-stage optimisation, checkpoints, resume) and validation.

`fixtures` holds directory-backed artifact readers/writers and fabricated
frames/graphs/labels artifacts for tests and benchmarks only.
"""
