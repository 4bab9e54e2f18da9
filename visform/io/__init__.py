"""Input and output: frame sources (video, image folder, dataset, camera,
stream), markers files, run logs, labelled-frames datasets, and the robots'
wire link."""
