"""``hil calibrate``: open parameters fitted to measured figures over campaign runs (calfile: the file's schema;
linear: parameters rescaled from a run's booked losses; fit: the least squares; report: overlay and pages)."""
