"""Deep SORT (Wojke et al. 2017), written for this project.

`kalman` (constant-velocity filter on x, y, a, h), `matching` (cost matrices,
gating, cascade), `tracker` (track life cycle), `embedders` (appearance).
"""
