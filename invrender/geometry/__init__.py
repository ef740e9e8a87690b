"""Neural SDF geometry: networks with analytic spatial gradients, sphere tracing, meshing.
Pure Dr.Jit and numpy: no Mitsuba plugin is used here."""
