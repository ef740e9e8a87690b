"""Appearance models: IDR's neural renderer (baseline); the SVBRDF comes later. No Mitsuba here."""
