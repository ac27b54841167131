"""A generated sitcom episode: the textured living room as the set, posed anny actors, recurring cameras with
shots cut between them, and the full truth (shared/contracts/synthetic_truth.py)."""

from shared.synthetic.sitcom.config import SitcomEpisodeConfig, SitcomSeasonConfig, sitcom_config
from shared.synthetic.sitcom.generate import SitcomEpisode, generate_season, generate_sitcom_episode, load_truth

__all__ = ["SitcomEpisode", "SitcomEpisodeConfig", "SitcomSeasonConfig", "generate_season",
           "generate_sitcom_episode", "load_truth", "sitcom_config"]
