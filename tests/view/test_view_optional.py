"""The view is optional: the service and the other tools never import rerun-sdk."""
import subprocess
import sys


def test_the_service_and_the_tools_do_not_import_rerun():
    code = ("import sys; import service.loop, service.cli, service.tools, service.demo, service.view, sim.publishers; "
            "sys.exit(1 if any(m == 'rerun' or m.startswith('rerun.') for m in sys.modules) else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
