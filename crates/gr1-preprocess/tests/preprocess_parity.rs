//! GR-1's image pre-processing against PyTorch (`scripts/make_preprocess_fixture.py`): CALVIN's
//! 200x200 static and 84x84 gripper frames resized to 224 with torch's float bicubic and
//! ImageNet-normalised, within 1e-5.

use candle_core::{DType, Device};
use gr1_preprocess::image::preprocess_u8_hwc;

#[test]
fn calvin_frames_match_torch_bicubic_and_normalize() {
    let t = gr1_testkit::load_tensors(&gr1_testkit::fixture("preprocess/preprocess.safetensors"));
    for (name, side) in [("static", 200usize), ("gripper", 84)] {
        let img = &t[&format!("{name}_u8")];
        assert_eq!(img.dims(), &[side, side, 3]);
        let pixels = img.flatten_all().unwrap().to_vec1::<u8>().unwrap();
        let got = preprocess_u8_hwc(&pixels, side, side, 224, &Device::Cpu).unwrap();
        let want = &t[&format!("{name}_expected")];
        let d = gr1_testkit::max_abs_diff(&got, &want.to_dtype(DType::F32).unwrap());
        assert!(d <= 1e-5, "{name}: max abs diff {d}");
    }
}
