"""Bench helper process: a CPU hog (a Python busy loop, forever) for ``realtime_under_load``.

``python -m ballplate.lab.bench.hog_process``"""


def main() -> None:
    while True:
        pass


if __name__ == "__main__":
    main()
