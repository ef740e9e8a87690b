"""Environment light: equirectangular maps and (later) spherical-Gaussian lobes. No Mitsuba here."""
