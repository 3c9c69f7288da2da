"""The steward's review, after the fit: an overlay preview of each clip (source pixels, so only
ever in the private folder) and the override files written from what the steward decides."""
