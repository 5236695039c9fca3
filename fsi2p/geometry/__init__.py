"""Camera model, SE(3), PnP backends and registration metrics (shared by every other package)."""
