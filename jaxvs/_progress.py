"""Progress bars that cost nothing when hidden: ``tqdm.auto`` is imported only for a bar that
is shown. (Imported in a Jupyter kernel without ipywidgets, ``tqdm.auto`` warns "IProgress not
found" at once, whether or not a bar is then shown.)"""


class _Hidden:
    """A bar that is not shown: the calls the library makes on a bar, doing nothing."""

    def __init__(self, iterable=None):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable)

    def update(self, n=1):
        pass

    def set_postfix(self, *args, **kwargs):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def bar(iterable=None, *, show=True, **kwargs):
    """``tqdm.auto.tqdm(iterable, **kwargs)`` when ``show``; else a bar that does nothing (and
    no ``tqdm`` import)."""
    if not show:
        return _Hidden(iterable)
    from tqdm.auto import tqdm

    return tqdm(iterable, **kwargs)
