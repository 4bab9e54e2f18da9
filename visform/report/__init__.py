"""Reports: figures in the style of the seed's Figs. 3-11 and video overlays."""
