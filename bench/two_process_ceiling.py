"""Benchmark: how much of a second core this machine gives. The same compute (a 256x600
by 600x600 torch matmul loop with one thread, then a pure-Python loop) alone and as two
processes at once; the ratio of the two-at-once rate to the lone rate is the ceiling of
any 2-worker parallel efficiency here.

    .venv/bin/python bench/two_process_ceiling.py           # alone
    (.venv/bin/python bench/two_process_ceiling.py & .venv/bin/python bench/two_process_ceiling.py; wait)
"""
import time, os
os.environ["OMP_NUM_THREADS"]="1"
import torch; torch.set_num_threads(1)
import numpy as np
x = torch.randn(256, 600); w = torch.randn(600, 600)
t=time.perf_counter(); n=0
while time.perf_counter()-t < 8:
    for _ in range(50): y = x @ w
    n+=50
print("torch matmuls/s", n/(time.perf_counter()-t))
t=time.perf_counter(); k=0
while time.perf_counter()-t < 5:
    s=0
    for i in range(100000): s+=i
    k+=1
print("python loops/s", k/(time.perf_counter()-t))
