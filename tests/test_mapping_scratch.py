"""Work arrays that outlive a frame keep their memory while the shape fits."""

from __future__ import annotations

import torch

from lilmaps_cli.mapping.scratch import Scratch


def test_rows_reuse_the_memory_while_they_fit():
    s = Scratch()
    a = s.rows("targets", 100, 8, "cpu")
    assert a.shape == (100, 8) and a.dtype == torch.float32
    b = s.rows("targets", 60, 8, "cpu")  # fewer rows: the same memory
    assert b.shape == (60, 8) and b.data_ptr() == a.data_ptr()
    c = s.rows("targets", 200, 8, "cpu")  # more rows: a new array, kept from now on
    assert c.shape == (200, 8) and c.data_ptr() != a.data_ptr()
    assert s.rows("targets", 150, 8, "cpu").data_ptr() == c.data_ptr()
    assert s.rows("targets", 150, 4, "cpu").shape == (150, 4)  # another width: new
    other = s.rows("grads", 10, 4, "cpu", torch.bfloat16)
    assert other.dtype == torch.bfloat16
    assert s.rows("grads", 10, 4, "cpu").dtype == torch.float32  # another dtype: new


def test_a_device_without_index_matches_the_array_on_it():
    from lilmaps_cli.mapping.scratch import _same_device

    assert _same_device(torch.device("cuda", 0), torch.device("cuda"))
    assert _same_device(torch.device("cuda", 1), torch.device("cuda", 1))
    assert not _same_device(torch.device("cuda", 0), torch.device("cuda", 1))
    assert not _same_device(torch.device("cpu"), torch.device("cuda"))
    assert _same_device(torch.device("cpu"), torch.device("cpu"))
