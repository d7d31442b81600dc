"""The README's headline table, printed from this folder's `bera bench` results (means over the four tasks),
by session 30's script.

    python docs/results/paper/table1_refresh_s34/headline.py
"""
import os
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
sys.exit(subprocess.call([sys.executable, os.path.join(here, "..", "table1_refresh_s30", "headline.py"), here]))
