"""Vision stage: colour classes, blobs, bar pairing, pose from bars, search
windows. In: BGR frames and the robots' marker colours. Out: per-robot image
measurements (u, v, heading) with a detected flag."""
