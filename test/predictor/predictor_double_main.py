"""Runs the predictor node's real ``main`` with the deterministic double (for the signal test)."""

from __future__ import annotations

import sys

from predictor_doubles import EncodingPredictor

from dreamx_phi_ros.predictor.node import main

if __name__ == "__main__":
    sys.exit(main(sys.argv, predictor=EncodingPredictor()))
