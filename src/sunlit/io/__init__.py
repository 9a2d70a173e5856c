"""All file I/O: images (EXR, HDR, LDR with transfer functions), video, meshes."""
