"""DSPP model code: data sets, rig and skinning, networks, training, the checkpoint bundle.

Importable without FastAPI; `anny` and `pybullet` are needed only to build the data sets.
"""
