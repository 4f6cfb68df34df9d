"""Writes `dummy_data/`: a tiny ChaLearn IsoGD in the released on-disk layout.

    python datasets/chalearn_isogd/make_dummy_data.py            # -> datasets/chalearn_isogd/dummy_data
    python datasets/chalearn_isogd/make_dummy_data.py --out DIR

Four synthetic samples (`gesture_jax.data.synthetic.upper_body`, 2 frames
each, 320 x 240, 10 fps) are laid out as the ChaLearn archives unpack:

  IsoGD_phase_1/train/001/{M,K}_0000{1,2}.avi   IsoGD_phase_1/train_list.txt (labelled)
  IsoGD_phase_1/valid/001/{M,K}_00001.avi       IsoGD_phase_1/valid_list.txt (no labels)
  IsoGD_phase_2/test/001/{M,K}_00001.avi        IsoGD_phase_2/test_list.txt  (no labels)
  IsoGD_labels.zip                              valid_labels.txt, test_labels.txt

The same seed writes the same bytes.
"""

import argparse
import os
import shutil
import tempfile
import zipfile

from gesture_jax.data import isogd, isogd_layout
from gesture_jax.data.synthetic import upper_body

HERE = os.path.dirname(os.path.abspath(__file__))
# Samples per split taken from the synthetic set (official folder names).
TAKE = {'train': 2, 'validation': 1, 'test': 1}
PHASE = {
    'train': isogd_layout.PHASE_1, 'validation': isogd_layout.PHASE_1, 'test': isogd_layout.PHASE_2
}


def _write_zip(path: str, members: dict[str, str]) -> None:
  """A zip of text members with fixed timestamps (reproducible bytes)."""
  with zipfile.ZipFile(path, 'w', zipfile.ZIP_DEFLATED) as zf:
    for name, text in sorted(members.items()):
      info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
      info.external_attr = 0o644 << 16
      info.compress_type = zipfile.ZIP_DEFLATED
      zf.writestr(info, text)


def make_dummy_data(out_dir: str, seed: int = 0) -> dict[str, list[isogd.ListEntry]]:
  """Writes the dummy IsoGD into `out_dir` (replacing what a previous run wrote there).

  Args:
    out_dir: destination folder.
    seed: the synthetic generator's seed.

  Returns:
    {split: [ListEntry]} as written (paths relative to the phase folder,
    1-based labels), splits as in `splits.SPLITS`.
  """
  for name in (isogd_layout.PHASE_1, isogd_layout.PHASE_2, isogd_layout.LABELS_ZIP):
    path = os.path.join(out_dir, name)
    if os.path.isdir(path):
      shutil.rmtree(path)
    elif os.path.exists(path):
      os.remove(path)
  os.makedirs(out_dir, exist_ok=True)
  written, labels = {}, {}
  with tempfile.TemporaryDirectory() as tmp:
    synthetic = os.path.join(tmp, 'synthetic')
    upper_body.generate_dynamic_dataset(synthetic, subjects=upper_body.MIN_SUBJECTS, classes=2,
                                        videos_per_class=1, frames=(2, 2), seed=seed,
                                        progress=False)
    for split, count in TAKE.items():
      source = isogd.read_list_file(isogd.list_path(synthetic, split)).entries[:count]
      folder = isogd.split_folder(split)
      entries = []
      for index, entry in enumerate(source, 1):
        sub, m_name, k_name = isogd.video_name(index)
        new = isogd.ListEntry(f'{folder}/{sub}/{m_name}.avi', f'{folder}/{sub}/{k_name}.avi',
                              entry.label)
        for old, rel in ((entry.rgb, new.rgb), (entry.depth, new.depth)):
          target = os.path.join(out_dir, PHASE[split], rel)
          os.makedirs(os.path.dirname(target), exist_ok=True)
          shutil.copyfile(os.path.join(synthetic, old), target)
        entries.append(new)
      written[split] = entries
      list_file = os.path.join(out_dir, PHASE[split], f'{folder}_list.txt')
      if split == 'train':
        isogd.write_list_file(list_file, entries)
      else:
        # As released: valid / test lists without labels; labels in the zip.
        with open(list_file, 'w') as f:
          f.write(''.join(f'{e.rgb} {e.depth}\n' for e in entries))
        labels[f'{folder}_labels.txt'] = ''.join(isogd.format_list_line(e) + '\n' for e in entries)
  _write_zip(os.path.join(out_dir, isogd_layout.LABELS_ZIP), labels)
  return written


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--out', default=os.path.join(HERE, 'dummy_data'))
  parser.add_argument('--seed', type=int, default=0)
  args = parser.parse_args()
  make_dummy_data(args.out, args.seed)


if __name__ == '__main__':
  main()
