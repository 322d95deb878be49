"""LiLMaps mapping core: sparse octree, language decoder, Algorithm 1, measurement update,
the frame-by-frame mapper and the map file.

Heavy imports (torch) happen in the submodules; import what you need from them::

    from lilmaps_cli.mapping.mapper import run_mapping, MappingSummary
    from lilmaps_cli.mapping.mapfile import load_lilmaps_map, LiLMap
"""
