"""Forward kinematics of the whole bat tree (49 joints, 50 DH frames, 32 marker points) for
10,000 configurations on CPU, side by side with pytorch-kinematics on the same tree exported
as URDF (target: faster than it). Both compute every frame; ours also the points."""

from __future__ import annotations

import argparse

import torch

from kinematics import bat_skeleton, to_urdf

from _common import best_of, emit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configurations", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    for dtype in (torch.float64, torch.float32):
        tree = bat_skeleton(dtype=dtype)
        q = 0.5 * torch.randn(args.configurations, tree.n_joints, generator=generator, dtype=torch.float64).to(dtype)
        with torch.no_grad():
            frames_seconds = best_of(lambda t=tree, x=q: t.forward_kinematics(x), repeats=args.repeats)
            points_seconds = best_of(lambda t=tree, x=q: t.point_positions(x), repeats=args.repeats)
        record = {"configurations": args.configurations, "dtype": str(dtype).removeprefix("torch."),
                  "joints": tree.n_joints, "frames": tree.n_frames, "points": len(tree.point_names),
                  "ours_frames_seconds": frames_seconds, "ours_points_seconds": points_seconds}
        try:
            import pytorch_kinematics as pk
        except ImportError:
            record["pytorch_kinematics"] = "not installed (pip install -e '.[bench]')"
        else:
            chain = pk.build_chain_from_urdf(to_urdf(tree).encode()).to(dtype=dtype)
            order = [tree.joint_index(name) for name in chain.get_joint_parameter_names()]
            q_pk = q[:, order].contiguous()
            with torch.no_grad():
                pk_seconds = best_of(lambda c=chain, x=q_pk: c.forward_kinematics(x), repeats=args.repeats)
            record.update(pytorch_kinematics_seconds=pk_seconds, speedup=pk_seconds / points_seconds)
        emit("kinematics_fk_bat_tree", **record)


if __name__ == "__main__":
    main()
