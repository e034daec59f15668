"""What a sender's radio still holds when its next message comes (``channel.queue``).

A message's fragments are handed to the MAC when the medium opens for its frame; under
load some have not gone on the air when the next frame's message arrives. Two policies:

* ``drop_stale`` (default): the sender flushes them. Each frame's medium starts empty,
  and the fragments that missed the air count late in their own frame.
* ``carry``: a FIFO of at most ``limit`` fragments per sender. What had not started on
  the air by the end of its frame stays queued and goes out ahead of the next message,
  holding the air and colliding like any frame; a message that finds the queue full
  loses its tail (tail drop, as a bounded queue does). Carried fragments arrive after
  their own frame's deadline, so they only cost air: the policy shows what a stack
  without stale-message dropping does to the frames that follow.

A sender that is no longer on the air in the next frame (out of range, or no longer
among the senders) is taken to drop its queue.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Admitted:
    """One sender's queue for this frame: the carried fragments go first."""

    carried_bits: np.ndarray        # (C,) fragments from earlier frames, in queue order
    admitted: int                   # fragments of this frame's message that entered
    dropped: int                    # fragments of this message that found the queue full

    def bits(self, message_bits: np.ndarray) -> np.ndarray:
        """What the sender puts on the air this frame, in order."""
        return np.concatenate([self.carried_bits, message_bits[:self.admitted]])


@dataclass
class Backlog:
    """The queues of every sender of one method's medium, across frames."""

    policy: str = "drop_stale"
    limit: int = 256
    frame_s: float = 0.1
    _held: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def carries(self) -> bool:
        return self.policy == "carry"

    def admit(self, sender: int, message_bits: np.ndarray) -> Admitted:
        """This frame's queue of ``sender``, whose message has ``message_bits`` fragments."""
        n = len(message_bits)
        if not self.carries:
            return Admitted(np.zeros(0), n, 0)
        carried = self._held.pop(sender, np.zeros(0))
        room = max(0, self.limit - len(carried))
        return Admitted(carried, min(n, room), max(0, n - room))

    def keep(self, frames: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """After the frame: per sender, (bits, start_s) of everything it put on the air.
        Fragments that had not started by the end of the frame stay queued; senders
        absent from ``frames`` drop theirs."""
        if not self.carries:
            return
        self._held = {sender: bits[start >= self.frame_s]
                      for sender, (bits, start) in frames.items()
                      if np.any(start >= self.frame_s)}

    def held(self, sender: int) -> int:
        """Fragments ``sender`` still holds for the next frame."""
        return len(self._held.get(sender, ()))
