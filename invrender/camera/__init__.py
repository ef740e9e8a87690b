"""Camera models (pinhole rays with optional per-view pose refinement). No Mitsuba plugin."""
