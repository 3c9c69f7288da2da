"""anonymizer: videos of people in, an anonymized, action-preserving 3D body-mesh dataset out.

Importing the package has no side effects: no model is built, nothing is downloaded and no
logging is configured. Stages live in their own subpackages; :mod:`anonymizer.core` holds what
they share.
"""

__version__ = "0.1.0"
