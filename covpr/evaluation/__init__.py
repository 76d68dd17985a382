"""Descriptors, retrieval, recall@K and per-query results: the layer sweeps and reports build on.

- :func:`covpr.evaluation.descriptors.compute_descriptors` -> :class:`Descriptors` (database (Ndb, D),
  per-agent query descriptors (Q, N_max + 1, D) with a validity mask).
- :func:`covpr.evaluation.retrieval.retrieve` / :func:`rank_method`: faiss inner-product search.
- :func:`covpr.evaluation.recall.hits_at_k` / :func:`recall_at_k`: exact recall within a radius.
- :func:`covpr.evaluation.evaluate.evaluate_descriptors`: every method -> :class:`EvalResult` with
  :class:`QueryResult` records (query id, condition, distances, hits@K per method) for later grouping.
- :func:`covpr.evaluation.compression.compress_collaborators`: the descriptors after collaborators' messages
  are compressed and decoded (``pca256-int8``, ...), for the same ranking code.
"""
