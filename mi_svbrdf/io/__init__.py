"""File formats: EXR/PNG images, scan folders, videos, fit results."""
