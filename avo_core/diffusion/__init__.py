"""Trajectory diffusion baselines (the paper's Diffusion+T.O., +Contact Cost, Hybrid).

model.py: the model, its checkpoint; data.py: training trajectories from a dataset; train.py:
``avo train-diffusion``; planning.py: the solver hooks (initialiser, contact cost). Methods:
:mod:`avo_core.methods`.
"""
