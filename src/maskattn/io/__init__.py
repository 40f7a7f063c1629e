"""Every on-disk format of a run, one file each: chunk files, PLY / TUM / JSON, GLB, COLMAP, rerun."""

from maskattn.extras import require

require("recon", "maskattn.io")  # before any import that needs the extra: one message naming it
