from shared.jobs.repository import JobRepository

__all__ = ["JobRepository"]
