"""Faults for closed-loop runs, as wrappers: camera faults around the frame
source (:mod:`.camera`), world faults around the actuation (:mod:`.world`);
their parsing (:mod:`.spec`) and the measured recovery (:mod:`.recovery`)."""
