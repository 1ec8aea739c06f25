"""Imported by every Python process of a coverage run (mutation/mutation.py --collect puts this
folder on PYTHONPATH): line coverage of the repository's own files, labelled with the test that
runs them. A process a test starts inherits the test's id from pytest (PYTEST_CURRENT_TEST)."""

import os

if os.environ.get("UNIFLORAL_COVERAGE"):
    import coverage

    # the run's settings (data file, the files measured, thread and multiprocessing support for
    # the evaluation's environment servers) are in the file UNIFLORAL_COVERAGE names
    _test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" (", 1)[0]
    _cov = coverage.Coverage(
        data_suffix=True, context=_test, config_file=os.environ["UNIFLORAL_COVERAGE"]
    )
    _cov.start()

    import atexit

    atexit.register(lambda: (_cov.stop(), _cov.save()))
