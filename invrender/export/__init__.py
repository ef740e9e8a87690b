"""Assets and renders of a fitted run for other tools: baked meshes, relit EXRs."""
