"""Camera stage: world-to-image homography (pure functions), the renderer of
synthetic BGR frames and its image effects. In: true poses (n, 3). Out: frames
(H, W, 3) uint8 and projected labels."""
