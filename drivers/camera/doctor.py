"""``emobot doctor``'s check for the OpenCV camera driver: the source opens and gives a frame."""

from __future__ import annotations

from emobot.checks import Outcome, fail, in_daemon_thread, ok


async def check_camera(source: int | str, api: str = "any") -> Outcome:
    """``cv2.VideoCapture`` opens ``source`` and reads one frame."""
    import cv2

    api_pref = getattr(cv2, f"CAP_{api.upper()}", cv2.CAP_ANY) if api != "any" else cv2.CAP_ANY

    def grab() -> tuple[bool, tuple[int, ...] | None]:
        cap = cv2.VideoCapture(source, api_pref)
        try:
            if not cap.isOpened():
                return False, None
            ok_, frame = cap.read()
            return True, (frame.shape if ok_ and frame is not None else None)
        finally:
            cap.release()

    opened, shape = await in_daemon_thread(grab)
    if not opened:
        return fail(
            f"cannot open {source!r}",
            "list cameras with `v4l2-ctl --list-devices`; check the index/path, that the user "
            "is in group 'video', and that no other program holds the camera",
        )
    if shape is None:
        return fail(
            f"{source!r} opens but gives no frame",
            "replug the camera; try another fourcc (e.g. MJPG) or resolution in the config",
        )
    return ok(f"{source!r} gives {shape[1]}x{shape[0]} frames")
