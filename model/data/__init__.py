"""Data sets: anny shapes, mocap poses (DeepMimic clips, BVH), and their previews."""
