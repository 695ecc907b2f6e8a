"""Dataset pipelines end to end, like hloc's ``pipelines/``: ``python -m recipes.seven_scenes``, ``twelve_scenes``,
``colmap_project``."""
