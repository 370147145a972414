"""The mode weights of the two semantics, written from their equations
(docs/algorithm.md sections 3.4 and 4.8), one pixel at a time in plain Python."""
from __future__ import annotations


def paper_weights(counts, alpha):
    """The paper's eq. 6 with mn replaced by N = sum of cluster sizes."""
    N = sum(counts)
    if N == 1:
        return [1.0]
    w = []
    for k, c in enumerate(counts):
        if k == 0:
            w.append(alpha + (c - 1) * (1 - alpha) / (N - 1))
        else:
            w.append(c * (1 - alpha) / (N - 1))
    return w


def reference_weights(counts, alpha):
    """The authors' code's weights, literally: see docs/algorithm.md."""
    M = sum(counts)
    D = max(M - 1, 1)
    w = [(1 - alpha) * c / D for c in counts]
    w[0] += alpha - (1 - alpha) / D
    s = sum(w)
    return [v / max(s, 1.0) for v in w]


def weights(counts, semantics, alpha):
    if semantics == "dbscan":
        return paper_weights(counts, alpha)
    if semantics == "reference":
        return reference_weights(counts, alpha)
    raise ValueError(semantics)
