"""Body models behind one small interface: parameters in, vertices and keypoints out."""
