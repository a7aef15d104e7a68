"""Installed copies of the top-level tasks/, agents/ and leaderboard/ folders."""
