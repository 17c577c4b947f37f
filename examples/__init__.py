"""Systems of users' own, outside the package: each names its env, predicate and expert in
``conf/examples/<name>.yaml`` (run from the repository root, so ``examples`` imports)."""
