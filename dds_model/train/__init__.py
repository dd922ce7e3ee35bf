"""Training against measured scans: the loop, the losses, the fitted parameters."""
