"""Expected output of GR-1's image pre-processing, computed with PyTorch.

The official evaluation (bytedance/GR-1 evaluation/calvin_evaluation.py, torchvision 0.13.1)
applies ToTensor, then T.Resize((224, 224), BICUBIC) to the float tensor, which is
torch.nn.functional.interpolate(mode="bicubic", align_corners=False) without antialiasing, then
T.Normalize(ImageNet mean, std). This script writes random CALVIN-sized frames (200x200 static,
84x84 gripper) and their pre-processed tensors to tests/fixtures/preprocess/preprocess.safetensors.

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch==2.15.0 numpy safetensors
    /tmp/tv/bin/python scripts/make_preprocess_fixture.py
"""
import torch
from safetensors.torch import save_file

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)


def preprocess(hwc_u8):
    x = hwc_u8.permute(2, 0, 1).float() / 255.0  # ToTensor
    x = torch.nn.functional.interpolate(x[None], size=(224, 224), mode="bicubic", align_corners=False)[0]
    return (x - MEAN) / STD  # Normalize


g = torch.Generator().manual_seed(0)
out = {}
for name, side in [("static", 200), ("gripper", 84)]:
    img = torch.randint(0, 256, (side, side, 3), generator=g, dtype=torch.uint8)
    out[f"{name}_u8"] = img
    out[f"{name}_expected"] = preprocess(img).contiguous()
save_file(out, "tests/fixtures/preprocess/preprocess.safetensors")
print({k: tuple(v.shape) for k, v in out.items()})
