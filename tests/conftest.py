"""Hypothesis profiles for the whole suite, loaded before any test module is imported.

``ci`` (the default) is derandomised: every run, CI's and a developer's, draws the
same examples, so a property passes or fails for the code, never for the seed. No
deadline (the machine is shared; a slow draw is no failure) and no example database
(nothing to carry between CI's fresh clones); a failure prints the blob that
``@reproduce_failure`` replays. ``explore`` searches wider for a developer who asks
(``HYPOTHESIS_PROFILE=explore``, or pytest's ``--hypothesis-profile=explore``): new
random draws every run, ten times the examples, and failures kept in the local
``.hypothesis/`` database and replayed first. A property that pins ``max_examples``
for its cost keeps it under either profile, so exploring it means running it again.

Boundaries that random draws almost never hit (a budget equal to an encoded size,
a fragment at the MTU) are not left to either profile: they are ``@example``s or
strategies built to land on them, and hand-built tests beside the properties.
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, max_examples=100, deadline=None,
                          database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, max_examples=1000, deadline=None,
                          print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
