"""UDP addresses as pymavlink and MAVSDK spell them: udpout: (this end sends) and udpin: (listens)."""

import pytest

from wire.addresses import parse_udp


def test_each_option_takes_its_own_direction():
    assert parse_udp("udpout:127.0.0.1:14550", "gcs", "udpout") == ("127.0.0.1", 14550)
    assert parse_udp("udpin:0.0.0.0:14540", "mavlink", "udpin") == ("0.0.0.0", 14540)


@pytest.mark.parametrize(
    "text, direction, says",
    [
        ("udp:127.0.0.1:14550", "udpout", "write udpout:127.0.0.1:14550 (the gcs end sends to that address"),
        ("udpin:127.0.0.1:14550", "udpout", "write udpout:127.0.0.1:14550"),
        ("udp:127.0.0.1:14540", "udpin", "write udpin:127.0.0.1:14540 (the gcs end listens there"),
        ("udpout:127.0.0.1:14540", "udpin", "write udpin:127.0.0.1:14540"),
        ("udpout:127.0.0.1:0", "udpout", "expected udpout:HOST:PORT"),
        ("udpout:127.0.0.1:70000", "udpout", "expected udpout:HOST:PORT"),
        ("tcp:127.0.0.1:14550", "udpout", "expected udpout:HOST:PORT"),
        ("127.0.0.1:14550", "udpin", "expected udpin:HOST:PORT"),
    ],
)
def test_the_old_spelling_and_the_wrong_direction_are_refused_with_the_one_to_use(text, direction, says):
    with pytest.raises(
        ValueError, match=r"^gcs '" + text.replace(".", r"\.") + "': " + says.replace(".", r"\.").replace("(", r"\(")
    ):
        parse_udp(text, "gcs", direction)


def test_the_cli_says_the_new_spelling(capsys):
    from lbdsil.cli import main

    assert main(["world", "--gcs", "udp:127.0.0.1:14550"]) == 2
    assert "write udpout:127.0.0.1:14550" in capsys.readouterr().err
    assert main(["runtime", "--policy", "heuristic:cycle", "--sysid", "1", "--mavlink", "udp:127.0.0.1:14540"]) == 2
    assert "write udpin:127.0.0.1:14540" in capsys.readouterr().err
