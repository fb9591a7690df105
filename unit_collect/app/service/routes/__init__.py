"""One router per resource: health, datasets, episodes, recording, splits, jobs, viewer, live."""
