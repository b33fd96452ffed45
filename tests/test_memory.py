"""dentdb.memory: the garbage collector's frozen generation."""
import subprocess
import sys
import textwrap


def test_freezing_collects_the_garbage_first_and_keeps_later_garbage_collectable():
    # a fresh interpreter: the freeze happens once per process
    script = textwrap.dedent("""
        import gc, weakref
        from dentdb.memory import freeze_long_lived_objects

        class Node:
            pass

        def cycle():
            a, b = Node(), Node()
            a.other, b.other = b, a
            return weakref.ref(a)

        kept = Node()
        before = cycle()          # garbage already: must be freed, not frozen for ever
        freeze_long_lived_objects()
        freeze_long_lived_objects()  # once per process: a second call changes nothing
        assert before() is None, "garbage made before the freeze was frozen"
        frozen = gc.get_freeze_count()
        assert frozen > 1000, frozen  # the imports' objects and `kept`
        after = cycle()
        gc.collect()
        assert after() is None, "garbage made after the freeze was not collected"
        assert gc.get_freeze_count() == frozen
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
