"""The paper's own numbers, transcribed for reference next to the reproduced tables.

Source: "AGPlace: Multi-modal Aerial-Ground Place Recognition" (CVPR 2025), Tables 1, 2, 4, 5 and 6
(KITTI360-AG, except Table 2: nuScenes-AG with a satellite database); recall in percent at 25 m.
Each entry says which table and which of the paper's rows it is; ``None`` where the paper reports no such
value (Table 2 gives R@1 and R@5 only).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperCell:
    """One cell of the paper: table, its row and column as the paper names them, R@1/5/10 (R@10 may be None)."""

    table: str
    row: str
    column: str
    r1: float
    r5: float
    r10: float | None

    def as_dict(self) -> dict:
        return {"table": self.table, "row": self.row, "column": self.column,
                "R@1": self.r1, "R@5": self.r5, "R@10": self.r10}


def _t1(row: str, sat: tuple[float, float, float], road: tuple[float, float, float]) -> list[PaperCell]:
    return [PaperCell("Table 1", row, "satellite", *sat), PaperCell("Table 1", row, "road map", *road)]


def _t2(row: str, full: tuple[float, float], cam: tuple[float, float], lidar: tuple[float, float]) -> list[PaperCell]:
    return [PaperCell("Table 2", row, "cams + LiDAR", *full, None), PaperCell("Table 2", row, "cams fail", *cam, None),
            PaperCell("Table 2", row, "LiDAR fail", *lidar, None)]


PAPER_CELLS: tuple[PaperCell, ...] = (
    # Table 1: KITTI360-AG, satellite | road map, R@1/5/10 (a selection: the rows that have a counterpart here)
    *_t1("CosPlace (ResNet-18)", (22.8, 38.9, 47.4), (17.4, 31.1, 38.8)),
    *_t1("MixVPR (ResNet-18)", (19.4, 30.5, 37.3), (19.3, 32.0, 39.1)),
    *_t1("ArcGeo (ConvNeXt-t)", (28.2, 41.3, 48.5), (24.4, 39.6, 46.5)),
    *_t1("MinkLoc3DV2", (26.5, 39.1, 46.0), (23.3, 36.0, 43.8)),
    *_t1("BEVPlace", (22.3, 33.9, 40.8), (23.6, 35.5, 41.4)),
    *_t1("Lip-Loc", (29.9, 42.2, 49.0), (24.5, 35.6, 42.4)),
    *_t1("MinkLoc++", (28.9, 39.3, 44.9), (26.5, 40.8, 48.8)),
    *_t1("AdaFusion", (26.5, 39.6, 47.8), (27.2, 41.6, 49.3)),
    *_t1("AGPlace", (32.0, 47.6, 54.9), (28.2, 43.3, 52.0)),
    # Table 2: nuScenes-AG, satellite database, R@1/5 with both sensors, the cameras failing, the LiDAR failing
    *_t2("MinkLoc++", (70.4, 82.1), (16.9, 27.3), (2.6, 7.3)),
    *_t2("AdaFusion", (71.9, 82.3), (9.0, 17.8), (3.5, 6.7)),
    *_t2("AGPlace w/o stg. 2", (73.9, 84.2), (19.2, 30.1), (6.9, 16.7)),
    *_t2("AGPlace", (75.6, 87.2), (22.8, 33.1), (12.9, 23.0)),
    # Table 4: module ablation, KITTI360-AG satellite
    PaperCell("Table 4", "full", "satellite", 32.0, 47.6, 54.9),
    PaperCell("Table 4", "full w/o stage 1", "satellite", 28.5, 43.9, 51.0),
    PaperCell("Table 4", "full w/o stage 2", "satellite", 30.6, 45.3, 53.0),
    PaperCell("Table 4", "full w/o L_MVMM", "satellite", 30.9, 45.2, 51.7),
    # Table 5: state updating method and fusion direction, KITTI360-AG satellite
    PaperCell("Table 5", "w/ MLP", "satellite", 30.0, 45.2, 51.9),
    PaperCell("Table 5", "w/ attention", "satellite", 30.4, 45.4, 52.8),
    PaperCell("Table 5", "w/ ODE", "satellite", 32.0, 47.6, 54.9),
    PaperCell("Table 5", "block 1 -> block L", "satellite", 31.7, 46.8, 54.0),
    PaperCell("Table 5", "block 1 <- block L", "satellite", 32.0, 47.6, 54.9),
    # Table 6: aerial modality, image + point cloud queries, KITTI360-AG
    PaperCell("Table 6", "satellite", "KITTI360-AG", 32.0, 47.6, 54.9),
    PaperCell("Table 6", "roadmap", "KITTI360-AG", 28.2, 43.3, 52.0),
    PaperCell("Table 6", "satellite + roadmap", "KITTI360-AG", 34.7, 48.7, 55.9),
)


def paper_cell(table: str, row: str, column: str) -> PaperCell:
    """The transcribed cell; KeyError naming it when there is none."""
    for c in PAPER_CELLS:
        if (c.table, c.row, c.column) == (table, row, column):
            return c
    raise KeyError(f"no transcribed paper cell {table} / {row} / {column}")
