"""PPO for two-player games: truncation-aware GAE, the clipped loss, and a pure `make_train`."""
