"""The rig workbench, ``visform workbench SOURCE``: a page on 127.0.0.1 to step
through a source's frames, click what the calibration commands read (robot
centres, floor points, straight lines, a region of interest) and label frames,
then calibrate and check the tracker from the page.

- ``frames``: random access to the frames of any source `visform track` takes,
  live sources captured into numbered frames on request;
- ``store``: the clicks of every mode, each written as its command's file;
- ``actions``: calibrate (colours, homography, lens) and check (track, reasons,
  recall against the labels) with the commands' own code;
- the HTTP server and the page on top of them.
"""
