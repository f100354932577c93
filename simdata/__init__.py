"""simdata: procedural NOCS-category shapes and CAMERA25-style RGB-D scenes."""
