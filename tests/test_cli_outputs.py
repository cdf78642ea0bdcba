"""The one output rule (mifly/cli/outputs.py, hw_docs/cli.md §3): a device node or pipe is written in place and never
renamed over, an existing file is replaced only with --overwrite and then atomically, the location is checked before
the work."""
from __future__ import annotations

import os
import stat

import pytest

from mifly.cli.errors import CliError
from mifly.cli.main import main
from mifly.cli.outputs import check_output, check_output_dir, output_path, write_output


def run(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def _node(tmp_path, name, major, minor):
    """A character device node of our own (e.g. 1:7, the kernel's /dev/full) in tmp_path; skipped without root."""
    path = tmp_path / name
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(major, minor))
    except PermissionError:
        pytest.skip("creating a device node needs root")
    return path


def test_a_device_node_is_written_in_place_never_renamed_over(tmp_path, emu, capsys):
    """`anchor dump -o /dev/full --overwrite` (as root) used to exit 0 and replace the node with a regular file."""
    full = _node(tmp_path, "full", 1, 7)
    code, out, err = run(capsys, "anchor", "dump", emu.device, "-o", str(full), "--overwrite")
    assert code == 1 and err == f"mifly: error: cannot write --output {full}: No space left on device\n"
    assert stat.S_ISCHR(os.lstat(full).st_mode) and not list(tmp_path.glob(".mifly-*"))
    null = _node(tmp_path, "null", 1, 3)
    code, out, err = run(capsys, "anchor", "dump", emu.device, "-o", str(null))   # in place: nothing is replaced
    assert code == 0 and err == "" and stat.S_ISCHR(os.lstat(null).st_mode)


def test_a_pipe_is_written_in_place(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    out = check_output(fifo, "-o")
    assert out.kind == "in-place"
    r = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        write_output(out, "a,b\n")
        assert os.read(r, 100) == b"a,b\n"
    finally:
        os.close(r)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_the_rule(tmp_path):
    (tmp_path / "f").write_text("old")
    (tmp_path / "d").mkdir()
    os.symlink(tmp_path / "f", tmp_path / "link")
    os.symlink(tmp_path / "gone", tmp_path / "dangling")
    with pytest.raises(CliError, match=r"-o .*/f exists: choose another file or pass --overwrite") as e:
        check_output(tmp_path / "f", "-o")
    assert e.value.exit_code == 2
    with pytest.raises(CliError, match="is a directory"):
        check_output(tmp_path / "d", "-o", overwrite=True)
    with pytest.raises(CliError, match="symbolic link to a file that does not exist"):
        check_output(tmp_path / "dangling", "-o", overwrite=True)
    with pytest.raises(CliError, match="cannot go to stdout"):
        check_output("-", "-o")
    with pytest.raises(CliError, match=r"/proc/x cannot be written: No such file or directory"):
        check_output("/proc/x", "-o")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(CliError, match="a recording must be a regular file"):
        check_output(fifo, "-o", stream=True)
    assert check_output("-", "-o", stdout_ok=True).kind == "stdout"
    assert check_output(tmp_path / "new", "-o").kind == "new"
    # through a link: the file it points to is replaced, the link stays
    write_output(check_output(tmp_path / "link", "-o", overwrite=True), "new")
    assert os.path.islink(tmp_path / "link") and (tmp_path / "f").read_text() == "new"
    with pytest.raises(CliError, match="exists and is not a directory"):
        check_output_dir(tmp_path / "f", "-o")


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "poses.csv"
    target.write_text("old")
    out = check_output(target, "-o", overwrite=True)
    with pytest.raises(RuntimeError):
        with output_path(out) as tmp:
            open(tmp, "w").write("half")
            raise RuntimeError("the writer failed")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]


def test_a_device_that_appears_during_the_work_is_not_renamed_over(tmp_path):
    target = tmp_path / "out.yaml"
    out = check_output(target, "-o")
    with pytest.raises(CliError, match="no longer a regular file") as e:
        with output_path(out) as tmp:
            open(tmp, "w").write("data")
            os.mkfifo(target)                        # something else puts a pipe there meanwhile
    assert e.value.exit_code == 2 and stat.S_ISFIFO(os.lstat(target).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.yaml"]


def test_radar_configure_save_and_capture_follow_the_rule(tmp_path, capsys):
    import socket

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    code, out, err = run(capsys, "radar", "capture", "loop://", "-o", str(fifo), "--seconds", "1")
    assert code == 2 and err == (f"mifly: error: -o {fifo} is a character device or pipe (a recording must be a "
                                 "regular file): it is never written over; choose a file\n")
    sock = tmp_path / "sock"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(sock))
        code, out, err = run(capsys, "radar", "configure", "loop://", "--save", str(sock))
    assert code == 2 and err == f"mifly: error: --save {sock} is a socket: it is never written over; choose a file\n"


def test_calibrate_solve_checks_its_output_before_the_solve(tmp_path, capsys):
    """It used to print a raw FileNotFoundError after the whole solve."""
    code, out, err = run(capsys, "calibrate", "solve", str(tmp_path / "none.mcap"), "-o", "/proc/x.yaml")
    assert code == 2 and err == "mifly: error: -o /proc/x.yaml cannot be written: No such file or directory\n"
    (tmp_path / "cal.yaml").write_text("keep")
    code, out, err = run(capsys, "calibrate", "solve", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "cal.yaml"))
    assert code == 2 and "exists: choose another file or pass --overwrite" in err
    code, out, err = run(capsys, "calibrate", "simulate", "--seed", "1", "-o", "/sys/mifly-nope")
    assert code == 2 and err == "mifly: error: -o /sys/mifly-nope cannot be created: Operation not permitted\n"


def test_an_output_that_is_an_input_is_refused_even_with_overwrite(tmp_path, capsys):
    from test_recording_cli import write_flight

    rec = write_flight(tmp_path / "f.mcap", n=2)
    code, out, err = run(capsys, "localize", str(rec), "-o", str(rec), "--overwrite")
    assert code == 2 and err == (f"mifly: error: -o {rec} is the recording, calibration or IMU noise file this command reads "
                                 f"({rec}): write the output elsewhere\n")
    assert rec.read_bytes().startswith(b"\x89MCAP")


def test_dev_stdout_is_written_in_place_when_it_is_a_pipe(tmp_path):
    """/dev/stdout resolves to /proc/self/fd/1 → 'pipe:[…]', which is no path: it is opened by its own name."""
    import subprocess
    import sys

    from test_recording_cli import write_flight

    rec = write_flight(tmp_path / "f.mcap", n=2)
    p = subprocess.run([sys.executable, "-c", "from mifly.cli.main import main; main()", "localize", str(rec), "-o",
                        "/dev/stdout"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("t_s,x_m,y_m,z_m,qw,qx,qy,qz,status")


def test_run_rehearse_and_guide_follow_the_one_rule_before_touching_anything(tmp_path, capsys):
    """An existing --record / -o is refused (exit 2, the option named) before any board, link or emulator starts;
    a directory or a device is never taken for a recording."""
    from mifly.cli.main import main

    def cli(argv):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        return exc.value.code, capsys.readouterr().err

    old = tmp_path / "old.mcap"
    old.write_bytes(b"keep")
    cases = [
        ["run", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink", "udpin:127.0.0.1:0",
         "--anchor-h-hz", "40000", "--anchor-v-hz", "66000", "--anchor-heading-deg", "0", "--record", str(old)],
        ["rehearse", "--seconds", "1", "--record", str(old)],
        ["calibrate", "guide", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink",
         "udpin:127.0.0.1:0", "-o", str(old), "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
         "--lever-arm", "H=0,0,0", "--lever-arm", "V=0,0,0"],
    ]
    for argv in cases:
        code, err = cli(argv)
        assert code == 2 and "exists: choose another file or pass --overwrite" in err, (argv[0], err)
        assert old.read_bytes() == b"keep"
    for target in (str(tmp_path), "/dev/null"):
        code, err = cli(["rehearse", "--seconds", "1", "--record", target])
        assert code == 2 and "--record" in err and "Traceback" not in err, err
