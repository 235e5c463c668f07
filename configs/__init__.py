"""The presets, one ``get_config()`` per module: ``paper`` (the paper's), ``cpu`` (the shipped
model's), ``quick`` (a demo run of the CPU network), ``tiny`` (tests and smoke runs).

    from configs import cpu                       # from the repository root
    config = cpu.get_config()
    config = jaxnormals.config.load_preset("configs/cpu.py")   # the same, from a path
"""
