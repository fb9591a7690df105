"""Shape of the loader tests' store (see conftest.store_path)."""

N_EPISODES = 8
FRAMES = 8
