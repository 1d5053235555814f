"""Runs the predictor node's real ``main`` with the deterministic double (for the signal test)."""

from __future__ import annotations

import faulthandler
import signal
import sys

from predictor_doubles import EncodingPredictor

from dreamx_phi_ros.predictor.node import main

if __name__ == "__main__":
    # SIGUSR1 prints every thread's stack to stderr: the signal test asks for it when the node
    # does not exit in time, so that a hang says where it is.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    sys.exit(main(sys.argv, predictor=EncodingPredictor()))
