"""The base of the rig's resources that hold a PyBullet client: leaving a ``with`` closes them."""

from __future__ import annotations

from types import TracebackType


class ClosedOnExit:
    """A context manager whose exit calls ``self.close()`` (which subclasses define)."""

    def close(self) -> None:
        raise NotImplementedError

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
