"""Task plugins for ``gf evaluate --task NAME``, registered through the ``gf.tasks`` entry points."""
