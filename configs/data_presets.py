"""Data configs for `xoftr_jax.data.build_train_loader` / `build_eval_loader`.

`get_config(preset)` returns a ConfigDict with one data config per split
(`train`, and `val` or `test`), each a `loader_config()` with its sources:

* 'megadepth_vistir': the official visible/thermal fine-tuning data
  (configs/data/megadepth_vistir_trainval_640.py): MegaDepth pairs with the
  pseudo-thermal augmentation, scene balanced (100 per scene), validated on
  METU-VisTIR.
* 'kaist_pretrain': the official MIM pretraining data (configs/data/pretrain.py).
* 'roadscene': aligned visible/infrared pairs + random homographies.
* 'image_folder': any folder of visible images (homography + pseudo-thermal).

Roots default to the official relative paths (`data/...`); point them at your
copy, e.g. `config.train.sources.megadepth.root = '/data/megadepth/train'`.
"""
import ml_collections


def loader_config() -> ml_collections.ConfigDict:
  """Loader options shared by every data config (sources added by the caller)."""
  config = ml_collections.ConfigDict()
  config.seed = 66               # official TRAINER.SEED
  config.worker_count = 2        # grain worker processes (0 = in the main process)
  config.read_threads = 2        # threads per worker reading examples
  config.prefetch_buffer_size = 2  # batches buffered per worker
  config.coarse_stride = 8       # coarse masks are pixel_mask[::8, ::8]
  config.sampler = ml_collections.ConfigDict(dict(
      kind='shuffle',            # 'sequential' | 'shuffle' | 'scene_balance'
      n_samples_per_subset=200,  # scene_balance: official TRAINER.N_SAMPLES_PER_SUBSET
      replacement=True,          # official SB_SUBSET_SAMPLE_REPLACEMENT
      shuffle=True,              # official SB_SUBSET_SHUFFLE
      repeat=1))                 # official SB_REPEAT
  config.sources = ml_collections.ConfigDict()
  return config


def megadepth_source(split: str, root: str, npz_root: str, list_path: str):
  return ml_collections.ConfigDict(dict(
      kind='megadepth', split=split, root=root, npz_root=npz_root, list_path=list_path,
      min_overlap_score=0.0, resize=640, df=8, pad=True, depth_pad_size=2000,
      load_depth=True, augment='pseudo_thermal', correct_image_paths=True))


def vistir_source(split: str, root: str, npz_root: str, list_path: str):
  return ml_collections.ConfigDict(dict(
      kind='vistir', split=split, root=root, npz_root=npz_root, list_path=list_path,
      resize=640, df=8, pad=False))


def kaist_source(split: str, root: str):
  return ml_collections.ConfigDict(dict(
      kind='kaist', split=split, root=root, frame_gap=2, resize=640, df=8,
      patch_size=64, mask_ratio=0.5, margins=(0.0, 0.4, 0.0, 0.0)))


def aligned_pairs_source(split: str, root: str, homographies_per_pair: int, random_swap: bool):
  return ml_collections.ConfigDict(dict(
      kind='aligned_pairs', split=split, root=root, folders=('visible', 'infrared'),
      split_file=None, num_test=50, homographies_per_pair=homographies_per_pair,
      random_swap=random_swap, resize=640, df=8, pad=True,
      scale_range=(0.8, 1.2), perspective_range=(-0.15, 0.15),
      rotation_range_deg=(-15.0, 15.0), pseudo_thermal=False))


def image_folder_source(root: str, include=None):
  return ml_collections.ConfigDict(dict(
      kind='image_folder', root=root, include=include, augment='pseudo_thermal', resize=640,
      df=8, pad=True,
      scale_range=(0.8, 1.2), perspective_range=(-0.15, 0.15),
      rotation_range_deg=(-15.0, 15.0)))


def get_config(preset: str = 'megadepth_vistir') -> ml_collections.ConfigDict:
  config = ml_collections.ConfigDict()
  train = config.train = loader_config()
  if preset == 'megadepth_vistir':
    index = 'data/megadepth/index'
    train.sampler.kind = 'scene_balance'
    train.sampler.n_samples_per_subset = 100
    train.sources.megadepth = megadepth_source(
        'train', 'data/megadepth/train', f'{index}/scene_info_0.1_0.7',
        f'{index}/trainvaltest_list/train_list.txt')
    val = config.val = loader_config()
    val.sources.vistir = vistir_source(
        'val', 'data/METU_VisTIR', 'data/METU_VisTIR/index/scene_info_val',
        'data/METU_VisTIR/index/val_test_list/val_list.txt')
  elif preset == 'kaist_pretrain':
    train.sources.kaist = kaist_source('train', 'data/kaist-cvpr15')
    val = config.val = loader_config()
    val.seed = 42                # official PRETRAIN.VAL_SEED: the same masks every validation
    val.sources.kaist = kaist_source('val', 'data/kaist-cvpr15')
  elif preset == 'roadscene':
    train.sources.roadscene = aligned_pairs_source('train', 'data/roadscene', 1, True)
    test = config.test = loader_config()
    test.seed = 0
    test.sources.roadscene = aligned_pairs_source('test', 'data/roadscene', 5, False)
  elif preset == 'image_folder':
    train.sources.images = image_folder_source('data/images')
  else:
    raise ValueError(f'unknown data preset {preset!r}; expected megadepth_vistir, '
                     'kaist_pretrain, roadscene or image_folder')
  return config
