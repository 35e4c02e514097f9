import os
import sys

# the exact Riemann solver and other references live beside the tests
sys.path.insert(0, os.path.dirname(__file__))
