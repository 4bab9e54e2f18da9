"""Input and output: validated tables, frame sources (synthetic, video, image
folder, dataset, camera), logs and labelled-frames datasets."""
