"""The synthetic demo scene's parts: scene records (``spec``), procedural textures, the room mesh and its
furniture (``room``), the ray-cast renderer, camera trajectories; ``data_tools.synthetic_scene`` writes the
datasets and is the command."""
