"""Differentiable rendering: IDR-style neural-SDF rendering, and the Mitsuba-facing plugins."""
