"""Facial-emotion interpreter: head-camera frames → ``FaceEmotion`` (see ``handler``)."""
