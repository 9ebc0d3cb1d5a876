"""python -m pipeline.bench --out outputs/bench"""

from pipeline.bench.suite import main

if __name__ == "__main__":  # pragma: no cover
    main()
