"""Every on-disk format of a run, one file each: chunk files, PLY / TUM / JSON, GLB, COLMAP, rerun."""
