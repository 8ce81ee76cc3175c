MODULE CellCal
    !***********************************************************************************
    ! cellcal stop-and-scan motion module (task T_ROB1).
    !
    ! The PC (cellcal's ABB driver, over Robot Web Services) writes cc_target, cc_speed,
    ! cc_tool and cc_wobj, then cc_seq := cc_done + 1 LAST. This loop sees cc_seq <> cc_done,
    ! moves linearly to cc_target ending on a fine point, waits until the robot is in
    ! position (WaitRob \InPos), then sets cc_status := 0 and cc_done := cc_seq. A command
    ! that fails with a recoverable RAPID error ends with cc_status := ERRNO (the RobotWare
    ! errnum value, e.g. ERR_ROBLIMIT / ERR_OUTSIDE_REACH from the reachability check),
    ! cc_msg naming the ERR_ constant, and cc_done := cc_seq; the loop then waits for the
    ! next command. cc_status = -1 is this module's own code for cc_speed <= 0.
    !
    ! cc_target is the TCP of the tooldata named by cc_tool, in the work object named by
    ! cc_wobj (with tool0 / wobj0: the flange in the robot base frame). mm, quaternion
    ! q1..q4 = w,x,y,z. Both names are looked up at run time with GetDataVal, so the
    ! tooldata / wobjdata must be task-global PERS data (declared in any loaded module).
    !
    ! See deploy/abb/README.md for loading, configuration and the handshake.
    !***********************************************************************************

    ! --- handshake data, read and written over RWS --------------------------------------
    PERS robtarget cc_target:=[[600,0,800],[0,0,1,0],[0,0,0,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]];
    PERS num cc_speed:=100;
    PERS string cc_tool:="tool0";
    PERS string cc_wobj:="wobj0";
    PERS num cc_seq:=0;
    PERS num cc_done:=0;
    PERS num cc_status:=0;
    PERS string cc_msg:="";

    ! --- the tool and work object of the current command (GetDataVal copies into these;
    !     MoveL needs PERS tooldata / wobjdata arguments) ------------------------------
    LOCAL PERS tooldata cc_tooldata:=[TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];
    LOCAL PERS wobjdata cc_wobjdata:=[FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];

    LOCAL VAR num cc_cmd:=0;
    LOCAL VAR speeddata cc_v:=[100,500,5000,1000];
    LOCAL VAR jointtarget cc_jt;

    ! --- optional EGM pose streaming (option 689-1 Externally Guided Motion) -------------
    ! TRUE after the integrator has configured the UdpUc transmission protocol named by
    ! CC_EGM_DEVICE (Configuration > Communication > Transmission Protocol: Type UDPUC,
    ! Remote Address = the cellcal PC, Remote Port Number = 6510, the driver's EGM port).
    LOCAL CONST bool CC_EGM_STREAM:=FALSE;
    LOCAL CONST string CC_EGM_DEVICE:="UCdevice";
    LOCAL VAR egmident cc_egm_id;

    PROC main()
        ! Whatever was pending when the program pointer was set to main is abandoned.
        cc_done:=cc_seq;
        IF CC_EGM_STREAM THEN
            ccStartStreaming;
        ENDIF
        WHILE TRUE DO
            WaitUntil cc_seq<>cc_done\PollRate:=0.04;
            ccExecute;
        ENDWHILE
    ENDPROC

    LOCAL PROC ccExecute()
        ! The sequence number is taken first: a cc_seq written during the move is a new
        ! command for the next iteration, not acknowledged by this one.
        cc_cmd:=cc_seq;
        IF cc_speed<=0 THEN
            cc_status:=-1;
            cc_msg:="cc_speed must be > 0";
            cc_done:=cc_cmd;
            RETURN;
        ENDIF
        GetDataVal cc_tool,cc_tooldata;
        GetDataVal cc_wobj,cc_wobjdata;
        cc_v:=v100;
        cc_v.v_tcp:=cc_speed;
        ! CalcJointT raises ERR_ROBLIMIT / ERR_OUTSIDE_REACH for an unreachable target, which
        ! the handler below records; a MoveL to such a target would stop the program instead.
        cc_jt:=CalcJointT(cc_target,cc_tooldata\WObj:=cc_wobjdata);
        MoveL cc_target,cc_v,fine,cc_tooldata\WObj:=cc_wobjdata;
        WaitRob \InPos;
        cc_status:=0;
        cc_msg:="";
        cc_done:=cc_cmd;
    ERROR
        cc_status:=ERRNO;
        TEST ERRNO
        CASE ERR_ROBLIMIT:
            cc_msg:="ERR_ROBLIMIT: target outside joint limits";
        CASE ERR_OUTSIDE_REACH:
            cc_msg:="ERR_OUTSIDE_REACH: target out of reach";
        CASE ERR_SYM_ACCESS:
            cc_msg:="ERR_SYM_ACCESS: unknown cc_tool or cc_wobj";
        CASE ERR_SYMBOL_TYPE:
            cc_msg:="ERR_SYMBOL_TYPE: cc_tool/cc_wobj has the wrong type";
        DEFAULT:
            cc_msg:="ERRNO "+NumToStr(ERRNO,0);
        ENDTEST
        cc_done:=cc_cmd;
        RETURN;
    ENDPROC

    LOCAL PROC ccStartStreaming()
        ! Streams the robot's position to the UdpUc device at 4 ms (250 Hz) without EGM
        ! position guidance: the robot keeps following this module's MoveL instructions.
        EGMReset cc_egm_id;
        EGMGetId cc_egm_id;
        EGMSetupUC ROB_1,cc_egm_id,"default",CC_EGM_DEVICE\Pose\CommTimeout:=1000000;
        EGMStreamStart cc_egm_id\SampleRate:=4;
    ERROR
        ! No EGM option, or the UdpUc device is missing / unreachable: run without streaming.
        cc_msg:="EGM streaming not started: ERRNO "+NumToStr(ERRNO,0);
        RETURN;
    ENDPROC
ENDMODULE
