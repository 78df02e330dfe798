"""``p2v egomotion``: :mod:`.cli` parses it; :mod:`.run` picks each subcommand's run and holds ``table`` and
``filters``; :mod:`.digits` and :mod:`.natural` pretrain and finetune on digits and on natural images (their
options in :mod:`.settings`); :mod:`.chain` runs the digit steps end to end, :mod:`.keypoints` the keypoint
matching; :mod:`.files` the small JSON/CSV/weights-file helpers they share."""


__all__: list[str] = []  # the ``p2v egomotion`` commands; the library is features.egomotion
