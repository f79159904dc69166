"""One router per resource: scenes, jobs, job outputs, workers, health."""
