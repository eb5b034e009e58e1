"""The flow family: relative poses from dense optical flow, chained or by pose graph (flow-essential; the base of
transnet).

Layers, each importing only those below it:
    dense.py      dense flow (OpenCV DIS / Farneback), flow options, end-point error
    twoview.py    the two-view fit on a flow (essential matrix) and its epipolar support, the graph edge check
    posegraph.py  chaining and pose-graph optimisation of relative poses (pure numpy/scipy)
    chain.py      the generic pipeline (pairs, flows, estimate, edge check, chain/graph); the estimator and the
                  edge check are passed in, so it imports neither essential.py nor twoview.py
    essential.py  the flow-essential method (twoview's fit as the estimator)
    visual.py     the family's recording views (flow fields, each pair's relative pose)
"""
