"""vpr.cli.serve: `vpr serve` refuses a busy port before it loads the index."""

import socket

from vpr.cli import main as cli


def test_a_busy_port_is_a_one_line_error_before_the_index_loads(city_index, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert cli(["serve", str(city_index), "--port", str(port)]) == 2
    out, err = capsys.readouterr()
    assert f"port {port} on 127.0.0.1 is in use (another vpr serve?); choose another with --port" in err
    assert "loaded index" not in err and "serving" not in out
