"""The errors a job function may raise, and what the worker does with each.

Their own module so that the job context, the file helpers and the job kinds can import
them without importing the package that registers the kinds (``service.jobs`` re-exports
them)."""

from __future__ import annotations


class JobError(Exception):
    """Base class of errors raised by job functions."""


class JobInputError(JobError):
    """Bad input: the job fails at once with this message, no retry."""


class RetryableError(JobError):
    """A transient problem: the job runs again (with backoff) while attempts remain."""


class JobCancelled(JobError):
    """Raised inside a job when it was cancelled (or its lease was lost)."""


__all__ = ["JobCancelled", "JobError", "JobInputError", "RetryableError"]
